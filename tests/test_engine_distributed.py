"""Rank logic: no-ops on one process; gathers, GlobalBatchNorm2d and rank 0's shared
outcome (``on_main`` / ``main_first`` / ``on_every_rank``) on two gloo processes."""

import json
import os
import socket
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp
from torch import nn

from nemopose.engine import distributed as D


def test_single_process_helpers_are_no_ops(monkeypatch):
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    ctx = D.init_distributed("cpu")
    assert (ctx.rank, ctx.world_size, ctx.backend, ctx.owns_group) == (0, 1, None, False)
    assert D.is_main_process() and D.world_size() == 1 and D.rank() == 0
    t = torch.arange(6.0).reshape(3, 2)
    assert D.all_gather_tensors(t)[0] is t and D.all_gather_cat(t) is t and D.all_reduce_sum(t) is t
    module = nn.Linear(2, 2)
    assert D.wrap_ddp(module, ctx) is module and D.unwrap(module) is module
    bn = nn.Sequential(nn.BatchNorm2d(3))
    assert D.convert_batchnorm(bn, "sync", ctx) is bn and isinstance(bn[0], nn.BatchNorm2d)
    with pytest.raises(ValueError, match="batch_norm"):
        D.convert_batchnorm(bn, "magic", ctx)
    with pytest.raises(ValueError, match="device"):
        D.resolve_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available"):
            D.resolve_device("cuda")


def test_more_processes_than_gpus_is_refused_before_nccl(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setattr(D.dist, "is_initialized", lambda: False)
    monkeypatch.setattr(D.dist, "init_process_group", lambda **kw: pytest.fail("must not reach NCCL"))
    for name, value in (("WORLD_SIZE", "4"), ("RANK", "2"), ("LOCAL_RANK", "2")):
        monkeypatch.setenv(name, value)
    with pytest.raises(ValueError, match=r"LOCAL_RANK is 2 but 2 CUDA devices.*nproc_per_node 2"):
        D.init_distributed("cuda")
    # torchrun (LOCAL_WORLD_SIZE set) with two processes on a one-GPU node is refused too
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "2")
    monkeypatch.setenv("LOCAL_RANK", "1")
    with pytest.raises(ValueError, match=r"LOCAL_RANK is 1 but 1 CUDA devices"):
        D.init_distributed("cuda")


def test_a_launcher_giving_each_process_its_own_gpu_uses_cuda_0(monkeypatch):
    # srun --gpus-per-task 1: every process sees one GPU, LOCAL_RANK still counts 0..N-1
    joined = {}
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    monkeypatch.setattr(torch.cuda, "set_device", lambda dev: joined.setdefault("current", dev))
    monkeypatch.setattr(D.dist, "is_initialized", lambda: False)
    monkeypatch.setattr(D.dist, "init_process_group", lambda **kw: joined.update(kw))
    monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)
    for name, value in (("WORLD_SIZE", "4"), ("RANK", "3"), ("LOCAL_RANK", "3")):
        monkeypatch.setenv(name, value)
    ctx = D.init_distributed("cuda")
    assert ctx.device == torch.device("cuda", 0) == joined["current"] == joined["device_id"]
    assert (ctx.rank, ctx.world_size, joined["backend"]) == (3, 4, "nccl")


def test_process_group_timeout_comes_from_the_environment(monkeypatch):
    from datetime import timedelta

    seen = []
    monkeypatch.setattr(D.dist, "is_initialized", lambda: False)
    monkeypatch.setattr(D.dist, "init_process_group", lambda **kw: seen.append(kw))
    for name, value in (("WORLD_SIZE", "2"), ("RANK", "1"), ("LOCAL_RANK", "1")):
        monkeypatch.setenv(name, value)
    monkeypatch.delenv(D.DIST_TIMEOUT_ENV, raising=False)
    D.init_distributed("cpu")
    monkeypatch.setenv(D.DIST_TIMEOUT_ENV, "2.5")
    D.init_distributed("cpu")
    assert [kw["timeout"] for kw in seen] == [timedelta(minutes=60), timedelta(seconds=150)]
    assert seen[0]["backend"] == "gloo" and seen[0]["rank"] == 1 and seen[0]["world_size"] == 2
    for bad in ("0", "-1", "ten", "nan", "inf"):
        monkeypatch.setenv(D.DIST_TIMEOUT_ENV, bad)
        with pytest.raises(
            ValueError, match=f"NEMOPOSE_DIST_TIMEOUT must be a positive number of minutes; got '{bad}'"
        ):
            D.init_distributed("cpu")
    assert len(seen) == 2  # refused before joining a group


def test_global_batchnorm_converts_and_matches_batchnorm_on_one_process():
    net = nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4))
    net[1].weight.data.uniform_(0.5, 1.5)
    ref = nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4))
    ref.load_state_dict(net.state_dict())
    D.GlobalBatchNorm2d.convert(net)
    assert isinstance(net[1], D.GlobalBatchNorm2d)
    x = torch.randn(2, 3, 6, 6)
    assert torch.allclose(net(x), ref(x), atol=1e-6)
    assert torch.allclose(net[1].running_var, ref[1].running_var)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world: int, port: int, x_all: torch.Tensor, g_all: torch.Tensor, state: dict, out_dir: str):
    os.environ.update(
        MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank)
    )
    torch.set_num_threads(1)
    ctx = D.init_distributed("cpu")
    try:
        assert ctx.owns_group and ctx.backend == "gloo" and D.is_distributed()
        # variable-size gathers: rank r has r + 1 rows (and rank 0 once has none)
        mine = torch.full((rank + 1, 2), float(rank))
        parts = D.all_gather_tensors(mine)
        empty = D.all_gather_tensors(torch.zeros(0 if rank == 0 else 2, 3))
        total = D.all_reduce_sum(torch.tensor([float(rank + 1)]))
        # GlobalBatchNorm2d on this rank's share of the batch (rank 0: 1 image, rank 1: 2 images)
        bn = D.GlobalBatchNorm2d(3)
        bn.load_state_dict(state)
        lo, hi = (0, 1) if rank == 0 else (1, 3)
        x = x_all[lo:hi].clone().requires_grad_(True)
        y = bn(x)
        (y * g_all[lo:hi]).sum().backward()
        torch.save(
            {
                "parts": parts,
                "empty": [p.shape for p in empty],
                "total": total,
                "y": y.detach(),
                "gx": x.grad,
                "gw": bn.weight.grad,
                "gb": bn.bias.grad,
                "running_mean": bn.running_mean,
                "running_var": bn.running_var,
            },
            os.path.join(out_dir, f"rank{rank}.pt"),
        )
    finally:
        D.shutdown_distributed(ctx)


def test_gathers_and_global_batchnorm_on_two_gloo_processes(tmp_path):
    torch.manual_seed(0)
    x_all = torch.randn(3, 3, 4, 5) * 2 + 1
    g_all = torch.randn(3, 3, 4, 5)
    ref = nn.BatchNorm2d(3)
    ref.weight.data.uniform_(0.5, 1.5)
    ref.bias.data.uniform_(-0.5, 0.5)
    state = {k: v.clone() for k, v in ref.state_dict().items()}
    mp.spawn(_worker, args=(2, _free_port(), x_all, g_all, state, str(tmp_path)), nprocs=2, join=True)
    r = [torch.load(tmp_path / f"rank{i}.pt") for i in range(2)]

    for res in r:
        assert [p.tolist() for p in res["parts"]] == [[[0.0, 0.0]], [[1.0, 1.0], [1.0, 1.0]]]
        assert [tuple(s) for s in res["empty"]] == [(0, 3), (2, 3)]
        assert float(res["total"]) == 3.0

    # oracle: plain BatchNorm2d on the whole batch in one process
    x = x_all.clone().requires_grad_(True)
    y = ref(x)
    (y * g_all).sum().backward()
    assert torch.allclose(torch.cat([r[0]["y"], r[1]["y"]]), y.detach(), atol=1e-5)
    assert torch.allclose(torch.cat([r[0]["gx"], r[1]["gx"]]), x.grad, atol=1e-5)
    # parameter gradients are per-rank shares that DDP sums (averages) later
    assert torch.allclose(r[0]["gw"] + r[1]["gw"], ref.weight.grad, atol=1e-5)
    assert torch.allclose(r[0]["gb"] + r[1]["gb"], ref.bias.grad, atol=1e-5)
    for res in r:
        assert torch.allclose(res["running_mean"], ref.running_mean, atol=1e-6)
        assert torch.allclose(res["running_var"], ref.running_var, atol=1e-6)


def _outcome_worker(rank: int, world: int, port: int, out_dir: str):
    os.environ.update(
        MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank)
    )
    os.environ[D.DIST_TIMEOUT_ENV] = "0.5"  # a rank left waiting fails in 30 s instead of hanging the test
    torch.set_num_threads(1)
    ctx = D.init_distributed("cpu")
    record = {}
    marker = Path(out_dir) / "marker"

    def first():
        if rank == 0:
            marker.write_text("rank 0 was here")
        return marker.read_text()  # the other ranks fail here unless rank 0 went first

    def fail():
        raise ValueError(f"bad field 'x' on rank {rank}")

    def fail_on_rank1():
        if rank == 1:
            raise ValueError("rank 1 cannot read the cache")
        return "fine on rank 0"

    def outcome(helper, fn):
        try:
            return ["returned", helper(fn)]
        except Exception as err:
            return [type(err).__name__, str(err)]

    try:
        record["first"] = D.main_first(first)
        record["on_main"] = D.on_main(lambda: f"ran on rank {rank}")
        record["every_rank"] = D.on_every_rank(lambda: rank * 10)
        for helper in (D.on_main, D.main_first, D.on_every_rank):
            for fn in (fail, fail_on_rank1):
                record[f"{helper.__name__} {fn.__name__}"] = outcome(helper, fn)
        record["group_still_works"] = float(D.all_reduce_sum(torch.ones(1)))
    finally:
        (Path(out_dir) / f"rank{rank}.json").write_text(json.dumps(record))
        D.shutdown_distributed(ctx)


def test_the_helpers_stop_every_rank_when_one_fails(tmp_path):
    mp.spawn(_outcome_worker, args=(2, _free_port(), str(tmp_path)), nprocs=2, join=True)
    r0, r1 = (json.loads((tmp_path / f"rank{r}.json").read_text()) for r in (0, 1))
    assert r0["first"] == r1["first"] == "rank 0 was here"
    assert r0["on_main"] == "ran on rank 0" and r1["on_main"] is None
    assert (r0["every_rank"], r1["every_rank"]) == (0, 10)
    rank0_failed = "rank 0 failed: ValueError: bad field 'x' on rank 0"
    rank1_failed = "rank 1 failed: ValueError: rank 1 cannot read the cache"
    own = {r: ["ValueError", f"bad field 'x' on rank {r}"] for r in (0, 1)}
    cache = ["ValueError", "rank 1 cannot read the cache"]
    expected = {  # (rank 0's outcome, rank 1's): a rank that did not fail itself stops, naming the one that did
        "on_main fail": (own[0], ["PeerFailed", rank0_failed]),
        "on_main fail_on_rank1": (["returned", "fine on rank 0"], ["returned", None]),  # rank 1 does not run it
        "main_first fail": (own[0], ["PeerFailed", rank0_failed]),  # rank 1 does not run it after rank 0 failed
        "main_first fail_on_rank1": (["PeerFailed", rank1_failed], cache),
        "on_every_rank fail": (own[0], own[1]),
        "on_every_rank fail_on_rank1": (["PeerFailed", rank1_failed], cache),
    }
    for key, (want0, want1) in expected.items():
        assert (r0[key], r1[key]) == (want0, want1), key
    assert r0["group_still_works"] == r1["group_still_works"] == 2.0


def test_on_one_process_the_work_just_runs():
    def fail():
        raise ValueError("plain")

    assert D.on_main(lambda: 3) == 3 and D.main_first(lambda: 4) == 4 and D.on_every_rank(lambda: 5) == 5
    for helper in (D.on_main, D.main_first, D.on_every_rank):
        with pytest.raises(ValueError, match="plain"):
            helper(fail)
