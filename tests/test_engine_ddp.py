"""DDP: ``torchrun --nproc_per_node 2 -m nemopose train`` (gloo, CPU) equals one process.

Two steps with a global batch of 4 split into 2 accumulation chunks, each chunk split
over the two processes (one image per process per chunk), synchronised BatchNorm in
training mode. Each DDP step is compared with the single-process step from the same
state (step 1 from the same initialisation; step 2 by resuming a single process from the
DDP checkpoint of step 1, so Adam's amplification of rounding noise in step 1 cannot
hide or fake a difference): parameters, BN statistics, Adam moments, feature banks and
the logged losses must agree to float tolerance.
"""

import json
import os
import shutil
import subprocess
import sys
from dataclasses import replace

import pytest
import torch

from ddp_checks import assert_same_adam_moments, assert_same_weights, free_port
from nemopose.engine import TrainConfig
from nemopose.engine.checkpoint import checkpoint_path, list_checkpoints, load_checkpoint
from nemopose.engine.toydata import write_toy_dataset
from nemopose.engine.trainer import train


def assert_same_state(a: dict, b: dict, lr: float) -> None:
    """Checkpoints ``a`` and ``b`` made by the same step from the same state agree to float
    rounding: weights and Adam moments (see ``ddp_checks``) and the feature banks."""
    assert a["step"] == b["step"]
    assert_same_adam_moments(a["optimizer"], b["optimizer"])
    assert_same_weights(a["extractor"], b["extractor"], lr)
    for name in ("vertex_features", "clutter_features", "num_vertices", "clutter_pointer"):
        assert torch.allclose(a["banks"][name].double(), b["banks"][name].double(), atol=1e-5), name


def test_two_gloo_processes_equal_a_single_process_run(tmp_path):
    root = write_toy_dataset(tmp_path / "toy", 8, num_subtypes=2)
    config = TrainConfig(
        data=str(root),
        category="box",
        backbone="resnet18",
        pretrained="none",
        feature_dim=16,
        decoder_channels=(32, 16),
        batch_size=4,
        accumulation_steps=2,
        max_steps=2,
        lr=1e-3,
        num_workers=0,
        num_clutter=12,  # small: the FIFO wraps within the two steps
        remove_near_pix=6.0,
        batch_norm="sync",
        device="cpu",
        progress=False,
        log_every=1,
        checkpoint_every=1,
    )
    flags = []
    for name, value in config.to_json().items():
        flag = "--" + ("mesh" if name == "mesh_type" else name).replace("_", "-")
        if isinstance(value, bool):
            flags.append(flag if value else f"--no-{flag[2:]}")
        elif isinstance(value, list):
            flags += [flag, ",".join(str(v) for v in value)]
        else:
            flags += [flag, str(value)]
    port = free_port()
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "1", "--nproc_per_node", "2"]
    cmd += ["--master_addr", "127.0.0.1", "--master_port", str(port), "-m", "nemopose", "train"]
    cmd += ["--out", str(tmp_path / "ddp"), *flags]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert proc.stdout.count("finished at step 2;") == 1  # rank 0 reports, rank 1 does not
    assert "FutureWarning" not in proc.stderr, proc.stderr[-3000:]

    ddp1, ddp2 = (load_checkpoint(checkpoint_path(tmp_path / "ddp", step)) for step in (1, 2))

    # step 1 from the same initial state
    train(replace(config, max_steps=1), tmp_path / "single")
    single1 = load_checkpoint(tmp_path / "single")
    assert_same_state(ddp1, single1, config.lr)
    # step 2 from the same state: resume a single process from the DDP checkpoint of step 1
    target = checkpoint_path(tmp_path / "from_ddp", 1)
    target.parent.mkdir(parents=True)
    shutil.copy(checkpoint_path(tmp_path / "ddp", 1), target)
    train(config, tmp_path / "from_ddp", resume=True)
    single2 = load_checkpoint(tmp_path / "from_ddp")
    assert single2["step"] == 2
    assert_same_state(ddp2, single2, config.lr)
    assert int(single2["banks"]["clutter_pointer"]) == (2 * 4 * 5) % 12  # 5 background cells per image

    # only rank 0 wrote: one metrics line per step, with the single-process losses
    ddp_lines = [json.loads(x) for x in (tmp_path / "ddp" / "metrics.jsonl").read_text().splitlines()]
    single_lines = [json.loads(x) for x in (tmp_path / "single" / "metrics.jsonl").read_text().splitlines()]
    single_lines += [json.loads(x) for x in (tmp_path / "from_ddp" / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in ddp_lines] == [m["step"] for m in single_lines] == [1, 2]
    for x, y in zip(ddp_lines, single_lines):
        assert x["loss"] == pytest.approx(y["loss"], rel=1e-5)


def test_a_refusal_on_rank0_stops_every_rank_under_a_plain_launcher(tmp_path):
    """Launched without torchrun (as srun does: each process gets its RANK), rank 0's
    refusal of a locked run folder must stop rank 1 too, instead of leaving it in the
    next collective until the timeout."""
    import fcntl

    root = write_toy_dataset(tmp_path / "toy", 4)
    run = tmp_path / "run"
    run.mkdir()
    with open(run / ".lock", "a+") as held:  # another training holds the folder
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        held.write("process 123 on elsewhere\n")
        held.flush()
        port = free_port()
        cmd = [
            sys.executable,
            "-m",
            "nemopose",
            "train",
            "--data",
            str(root),
            "--category",
            "box",
            "--out",
            str(run),
            "--backbone",
            "resnet18",
            "--pretrained",
            "none",
            "--device",
            "cpu",
            "--no-progress",
        ]
        procs = []
        for rank in (0, 1):
            env = {
                **os.environ,
                "OMP_NUM_THREADS": "1",
                "MASTER_ADDR": "127.0.0.1",
                "MASTER_PORT": str(port),
                "RANK": str(rank),
                "LOCAL_RANK": str(rank),
                "WORLD_SIZE": "2",
                "NEMOPOSE_DIST_TIMEOUT": "1",
            }
            procs.append(subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
        try:
            outputs = [p.communicate(timeout=45) for p in procs]  # the timeout: 60 s
        finally:
            for p in procs:
                p.kill()
    (out0, err0), (out1, err1) = outputs
    assert procs[0].returncode == 1 and "is being trained into by process 123 on elsewhere" in err0, err0[-2000:]
    assert procs[1].returncode == 1, err1[-2000:]
    assert "stopped: rank 0 failed: ConfigError:" in err1 and "Traceback" not in err0 + err1, err1[-2000:]


def _resume_worker(rank, port, root, run, out):
    import nemopose.engine.trainer as trainer_module

    os.environ.update(
        MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE="2", LOCAL_RANK=str(rank)
    )
    os.environ["NEMOPOSE_DIST_TIMEOUT"] = "0.5"  # a rank left waiting fails in 30 s instead of hanging the test
    torch.set_num_threads(1)
    if rank == 1:  # as if rank 1's node had the run folder on a disk of its own
        trainer_module.latest_checkpoint = lambda run_dir: None
    try:
        train(_tiny(root, max_steps=2), run, resume=True)
        outcome = ["trained"]
    except Exception as err:
        outcome = [type(err).__name__, str(err)]
    (out / f"outcome{rank}.json").write_text(json.dumps(outcome))


def _tiny(root, **over):
    values = dict(
        data=str(root),
        category="box",
        backbone="resnet18",
        pretrained="none",
        feature_dim=16,
        decoder_channels=(32, 16),
        batch_size=4,
        num_workers=0,
        num_clutter=12,
        remove_near_pix=6.0,
        device="cpu",
        progress=False,
        checkpoint_every=1,
    )
    values.update(over)
    return TrainConfig(**values)


def test_a_resume_is_refused_when_a_rank_does_not_see_rank0s_checkpoint(tmp_path):
    import torch.multiprocessing as mp

    root = write_toy_dataset(tmp_path / "toy", 4)
    run = tmp_path / "run"
    train(_tiny(root, max_steps=1), run)
    mp.start_processes(
        _resume_worker, args=(free_port(), root, run, tmp_path), nprocs=2, join=True, start_method="spawn"
    )
    kind0, msg0 = json.loads((tmp_path / "outcome0.json").read_text())
    kind1, msg1 = json.loads((tmp_path / "outcome1.json").read_text())
    assert kind1 == "ConfigError" and msg1 == (
        f"rank 1 sees no checkpoint in {run}, rank 0 sees step_00000001.pt: the run folder must be on a file system "
        "that every node shares"
    )
    assert kind0 == "PeerFailed" and msg0 == f"rank 1 failed: ConfigError: {msg1}"
    assert [p.name for p in list_checkpoints(run)] == ["step_00000001.pt"]  # nothing was trained


def _extractor_worker(rank, port, root, run, out):
    os.environ.update(
        MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE="2", LOCAL_RANK=str(rank)
    )
    os.environ["NEMOPOSE_DIST_TIMEOUT"] = "0.5"  # a rank left waiting fails in 30 s instead of hanging the test
    torch.set_num_threads(1)
    try:
        train(_tiny(root, max_steps=1, extractor="custom_extractor:unnormalized_on_rank1"), run)
        outcome = ["trained"]
    except Exception as err:
        outcome = [type(err).__name__, str(err)]
    (out / f"extractor{rank}.json").write_text(json.dumps(outcome))


def test_an_extractor_that_breaks_its_contract_on_one_rank_stops_every_rank(tmp_path):
    import torch.multiprocessing as mp

    root = write_toy_dataset(tmp_path / "toy", 4)
    try:
        mp.start_processes(
            _extractor_worker,
            args=(free_port(), root, tmp_path / "run", tmp_path),
            nprocs=2,
            join=True,
            start_method="spawn",
        )
    except mp.ProcessExitedException:
        # Under load, gloo has (once in many CI runs) aborted a process in the interpreter's
        # teardown, after its outcome was recorded: what this test checks is that outcome.
        if not all((tmp_path / f"extractor{r}.json").is_file() for r in (0, 1)):
            raise
    kind0, msg0 = json.loads((tmp_path / "extractor0.json").read_text())
    kind1, msg1 = json.loads((tmp_path / "extractor1.json").read_text())
    assert (
        kind1 == "ConfigError" and "custom_extractor:unnormalized_on_rank1" in msg1 and "expected unit vectors" in msg1
    )
    assert kind0 == "PeerFailed" and msg0 == f"rank 1 failed: ConfigError: {msg1}"
