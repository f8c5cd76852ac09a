"""``evaluate``: poses on prepared splits, resume, sharding (in one process and under two
gloo processes), the tables, and the CLI with a really trained tiny checkpoint.

Most tests use an *oracle* model: its "extractor" returns, for each toy image, the
mesh's own vertex features rendered at the image's annotated pose over a cluttered
background. The solver must then find the annotated pose, so the rows the tests compare
are meaningful poses, not the degenerate output of an untrained network.
"""

import json
import math
import os
import shutil
import socket
from dataclasses import replace
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp
from click.testing import CliRunner

from nemopose.cli import main
from nemopose.data.format import read_records
from nemopose.engine.toydata import write_toy_dataset
from nemopose.eval import (
    EvalError,
    PredictionFolder,
    evaluate,
    merge_shards,
    read_predictions,
    shard_indices,
    write_reports,
)
from nemopose.pose import PoseConfig
from pose_oracle import add_test_splits, oracle_model

CONFIG = PoseConfig(init_samples=144, steps=60)


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = write_toy_dataset(
        tmp_path_factory.mktemp("toy"), 6, crop_size=(128, 128), num_subtypes=2, target_vertices=120
    )
    return add_test_splits(root)


@pytest.fixture(scope="module")
def unsharded(toy, tmp_path_factory):
    """One full evaluation (both subtype modes, two splits) shared by several tests."""
    out = tmp_path_factory.mktemp("unsharded")
    summary = evaluate(
        oracle_model(toy),
        toy,
        out,
        splits=("test", "test_L1"),
        pose_config=CONFIG,
        subtype="both",
        batch_size=4,
        num_workers=0,
        device="cpu",
        progress=False,
    )
    return out, summary


def _rows(out, split="test", mode="given"):
    return read_predictions(out / "predictions" / "box" / f"{split}.{mode}.jsonl")


def test_shard_indices_partition_the_rows():
    parts = [shard_indices(10, r, 3) for r in range(3)]
    assert parts == [[0, 3, 6, 9], [1, 4, 7], [2, 5, 8]]
    assert sorted(sum(parts, [])) == list(range(10))
    with pytest.raises(ValueError, match="rank"):
        shard_indices(10, 3, 3)


def test_evaluate_recovers_poses_and_writes_the_tables(toy, unsharded):
    out, summary = unsharded
    assert summary.solved == {"test.given": 6, "test.all": 6, "test_L1.given": 6, "test_L1.all": 6}
    ids = [r.id for r in read_records(toy / "box" / "test" / "records.jsonl")]
    for split in ("test", "test_L1"):
        for mode in ("given", "all"):
            rows = _rows(out, split, mode)
            assert [r["id"] for r in rows] == ids  # merged in dataset order
            assert max(r["error_deg"] for r in rows) < 3.0
            assert all(r["subtype"] == r["gt_subtype"] for r in rows)
            assert all(r["mode"] == mode and r["split"] == split for r in rows)
    assert {r["level"] for r in _rows(out, "test_L1")} == {1}
    assert not list((out / "predictions" / "box").glob("*.rank*.jsonl"))  # shards merged away
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics) == {"NeMo-MultiCuboid", "NeMo-MultiCuboid w/o subtype"}
    mean = metrics["NeMo-MultiCuboid"]["test"]["mean"]
    assert mean["count"] == 6 and mean["acc_pi_6"] == 1.0 and mean["acc_pi_18"] == 1.0
    errors = sorted(r["error_deg"] for r in _rows(out))
    assert mean["median_error_deg"] == pytest.approx((errors[2] + errors[3]) / 2)
    table = (out / "table.md").read_text()
    row = next(line for line in table.splitlines() if line.startswith("| NeMo-MultiCuboid |"))
    cells = [c.strip() for c in row.split("|")[1:-1]]
    assert cells[1:3] == ["100.0", "100.0"]  # Acc pi/6 at L0, L1
    # no L2, L3 here: their columns are left out (an ObjectNet3D table has only L0)
    header = next(line for line in table.splitlines() if line.startswith("| Model |"))
    assert "Acc pi/6 ↑ L1" in header and "L2" not in header and len(cells) == 1 + 3 * 2


def _killed_run(out, run, file_name: str, count: int):
    """A run folder holding ``out``'s settings and, in ``file_name``, the first ``count``
    of its test predictions followed by a line torn by a killed run."""
    (run / "predictions" / "box").mkdir(parents=True)
    (run / "predictions" / "box" / "settings.json").write_text(
        (out / "predictions" / "box" / "settings.json").read_text()
    )
    lines = [json.dumps(r, sort_keys=True) for r in _rows(out)[:count]]
    (run / "predictions" / "box" / file_name).write_text("\n".join(lines) + "\n" + lines[0][:30])
    return run


def test_resume_skips_finished_images(toy, unsharded, tmp_path):
    out, _ = unsharded
    first = _rows(out)
    model = oracle_model(toy)
    run = _killed_run(out, tmp_path / "resume", "test.given.jsonl", 4)  # four finished images
    summary = evaluate(
        model,
        toy,
        run,
        splits=("test",),
        pose_config=CONFIG,
        subtype="given",
        batch_size=4,
        num_workers=0,
        device="cpu",
        progress=False,
    )
    assert summary.solved == {"test.given": 2} and summary.skipped == {"test.given": 4}
    assert model.extractor.calls == 2  # only the missing images were even looked at
    again = _rows(run)
    assert [r["id"] for r in again] == [r["id"] for r in first]
    for a, b in zip(again, first):
        assert a["azimuth"] == pytest.approx(b["azimuth"], abs=1e-6) and a["loss"] == pytest.approx(b["loss"], abs=1e-6)
    # a third run has nothing to do
    summary = evaluate(
        model, toy, run, splits=("test",), pose_config=CONFIG, batch_size=4, num_workers=0, device="cpu", progress=False
    )
    assert summary.solved == {"test.given": 0} and model.extractor.calls == 2


def test_resume_after_a_kill_mid_write_of_the_shard_file(toy, unsharded, tmp_path):
    """The realistic kill: rows are appended to the shard file while solving, so that is
    where a torn line is left; the resumed run appends after it."""
    out, _ = unsharded
    first = _rows(out)
    run = _killed_run(out, tmp_path / "killed", "test.given.rank0.jsonl", 3)
    summary = evaluate(
        oracle_model(toy),
        toy,
        run,
        splits=("test",),
        pose_config=CONFIG,
        subtype="given",
        batch_size=4,
        num_workers=0,
        device="cpu",
        progress=False,
    )
    assert summary.solved == {"test.given": 3} and summary.skipped == {"test.given": 3}
    assert [r["id"] for r in _rows(run)] == [r["id"] for r in first]


def test_other_settings_in_the_same_folder_are_refused(toy, unsharded):
    out, _ = unsharded
    with pytest.raises(EvalError, match=r"settings\.json.*'pose.steps': 60 there, 5 now"):
        evaluate(
            oracle_model(toy),
            toy,
            out,
            splits=("test",),
            pose_config=replace(CONFIG, steps=5),
            num_workers=0,
            device="cpu",
            progress=False,
        )
    # the torch solver (float32, as on CUDA) does not resume the numba kernels' predictions
    with pytest.raises(EvalError, match=r"settings\.json.*'pose.backend': 'numba' there, 'torch' now"):
        evaluate(
            oracle_model(toy),
            toy,
            out,
            splits=("test",),
            pose_config=replace(CONFIG, backend="torch"),
            num_workers=0,
            device="cpu",
            progress=False,
        )
    # nor other weights under the same checkpoint name and step (a run retrained into its folder)
    retrained = oracle_model(toy)
    with torch.no_grad():
        retrained.mesh_model.vertex_features[0, 0] *= -1
    assert retrained.path == oracle_model(toy).path and retrained.step == oracle_model(toy).step
    with pytest.raises(EvalError, match=r"settings\.json.*'weights_sha256': '[0-9a-f]{64}' there, '[0-9a-f]{64}' now"):
        evaluate(retrained, toy, out, splits=("test",), pose_config=CONFIG, num_workers=0, device="cpu", progress=False)


def test_other_data_in_the_same_folder_is_refused(toy, unsharded, tmp_path):
    """Ids like test_000000 recur across datasets, so resuming by id into a folder made
    from other records would mix their predictions; a new split is welcome."""
    import shutil

    from nemopose.data.format import records_path, write_records

    out, _ = unsharded
    data_file = out / "predictions" / "box" / "data.json"
    recorded = json.loads(data_file.read_text())
    assert set(recorded) == {"test", "test_L1"}
    assert recorded["test"]["records"] == str(records_path(toy, "box", "test").resolve())
    other = shutil.copytree(toy, tmp_path / "other")
    records = read_records(records_path(other, "box", "test"))
    write_records(
        records_path(other, "box", "test"), [replace(records[0], azimuth=records[0].azimuth + 0.5)] + records[1:]
    )
    model = oracle_model(toy)
    with pytest.raises(
        EvalError, match=r"data\.json: the 'test' predictions in this folder were made from other records"
    ):
        evaluate(
            model,
            other,
            out,
            splits=("test",),
            pose_config=CONFIG,
            subtype="both",
            num_workers=0,
            device="cpu",
            progress=False,
        )
    assert model.extractor.calls == 0
    # the same records under another path are the same data: all done already
    summary = evaluate(
        model,
        tmp_path / "other",
        out,
        splits=("test_L1",),
        pose_config=CONFIG,
        subtype="both",
        num_workers=0,
        device="cpu",
        progress=False,
    )
    assert summary.solved == {"test_L1.given": 0, "test_L1.all": 0} and model.extractor.calls == 0
    assert json.loads(data_file.read_text()) == {
        **recorded,
        "test_L1": {**recorded["test_L1"], "records": str(records_path(other, "box", "test_L1").resolve())},
    }


def test_a_folder_whose_first_run_failed_before_any_prediction_takes_new_settings_and_data(toy, tmp_path):
    """A run that stops on an unreadable image has written settings.json and data.json
    but no prediction: its folder is not "made with other settings"."""
    from nemopose.data.format import records_path, write_records

    data = shutil.copytree(toy, tmp_path / "data")
    image = data / "box" / read_records(records_path(data, "box", "test"))[2].image
    good = image.read_bytes()
    image.write_bytes(good[:40])  # cut short
    out = tmp_path / "out"
    with pytest.raises(Exception, match=image.name):
        evaluate(
            oracle_model(toy),
            data,
            out,
            splits=("test",),
            pose_config=replace(CONFIG, steps=5),
            num_workers=0,
            device="cpu",
            progress=False,
        )
    folder = out / "predictions" / "box"
    assert (folder / "settings.json").is_file() and not list(folder.glob("*.jsonl"))
    image.write_bytes(good)
    records = read_records(records_path(data, "box", "test"))
    write_records(
        records_path(data, "box", "test"), [replace(records[0], azimuth=records[0].azimuth + 0.5)] + records[1:]
    )
    summary = evaluate(
        oracle_model(toy), data, out, splits=("test",), pose_config=CONFIG, num_workers=0, device="cpu", progress=False
    )
    assert summary.solved == {"test.given": len(records)}
    assert json.loads((folder / "settings.json").read_text())["pose"]["steps"] == CONFIG.steps
    # with predictions on file, the folder's settings hold again
    with pytest.raises(EvalError, match=r"'pose.steps': 60 there, 5 now"):
        evaluate(
            oracle_model(toy),
            data,
            out,
            splits=("test",),
            pose_config=replace(CONFIG, steps=5),
            num_workers=0,
            device="cpu",
            progress=False,
        )


def test_a_data_json_that_is_not_an_object_is_refused_by_name(toy, tmp_path):
    folder = tmp_path / "out" / "predictions" / "box"
    folder.mkdir(parents=True)
    (folder / "data.json").write_text("[1, 2]")
    with pytest.raises(EvalError, match=r"data\.json: expected a JSON object of splits; got list"):
        evaluate(
            oracle_model(toy),
            toy,
            tmp_path / "out",
            splits=("test",),
            pose_config=CONFIG,
            num_workers=0,
            device="cpu",
            progress=False,
        )


def test_every_split_is_opened_before_any_is_solved(toy, tmp_path):
    model = oracle_model(toy)
    with pytest.raises(EvalError, match=r"category 'box' has no split 'test_L9'"):
        evaluate(
            model,
            toy,
            tmp_path / "typo",
            splits=("test", "test_L9"),
            pose_config=CONFIG,
            num_workers=0,
            device="cpu",
            progress=False,
        )
    assert model.extractor.calls == 0 and not list((tmp_path / "typo").rglob("*.jsonl"))


def _compare(rows_a, rows_b):
    assert [r["id"] for r in rows_a] == [r["id"] for r in rows_b]
    for a, b in zip(rows_a, rows_b):
        for key in ("azimuth", "elevation", "theta", "distance", "loss", "error"):
            assert a[key] == pytest.approx(b[key], abs=1e-6), key
        assert a["init_index"] == b["init_index"] and a["subtype"] == b["subtype"]


def test_sharded_equals_unsharded(toy, unsharded, tmp_path):
    out, _ = unsharded
    model = oracle_model(toy)
    for rank in range(2):
        summary = evaluate(
            model,
            toy,
            tmp_path,
            splits=("test",),
            pose_config=CONFIG,
            subtype="all",
            batch_size=2,
            num_workers=0,
            device="cpu",
            rank=rank,
            world_size=2,
            progress=False,
        )
        assert summary.solved == {"test.all": 3} and summary.table_file is None
    assert len(list((tmp_path / "predictions" / "box").glob("test.all.rank*.jsonl"))) == 2
    # a manual shard checks the folder itself: rank 1 with other settings is refused
    with pytest.raises(EvalError, match=r"'pose.steps': 60 there, 5 now"):
        evaluate(
            model,
            toy,
            tmp_path,
            splits=("test",),
            pose_config=replace(CONFIG, steps=5),
            subtype="all",
            num_workers=0,
            device="cpu",
            rank=1,
            world_size=2,
            progress=False,
        )
    # even before any shard has appended a row: shards start on their own
    fresh = tmp_path / "fresh"
    PredictionFolder(fresh, "box").check_settings({"model": "A", "steps": 60})  # what rank 0 wrote as it started
    assert not list(PredictionFolder(fresh, "box").path.glob("*.jsonl"))
    with pytest.raises(EvalError, match=r"fresh/predictions/box/settings.json: .* made with other settings"):
        evaluate(
            model,
            toy,
            fresh,
            splits=("test",),
            pose_config=CONFIG,
            subtype="all",
            num_workers=0,
            device="cpu",
            rank=1,
            world_size=2,
            progress=False,
        )
    ids = [r.id for r in read_records(toy / "box" / "test" / "records.jsonl")]
    merge_shards(tmp_path, "box", "test", "all", ids)
    write_reports(tmp_path)
    _compare(_rows(tmp_path, mode="all"), _rows(out, mode="all"))
    sharded = json.loads((tmp_path / "metrics.json").read_text())
    full = json.loads((out / "metrics.json").read_text())
    for cat, values in full["NeMo-MultiCuboid w/o subtype"]["test"].items():
        assert sharded["NeMo-MultiCuboid w/o subtype"]["test"][cat] == pytest.approx(values)


def test_manual_shards_share_the_folder_lock_a_whole_run_is_refused_while_one_runs(toy, tmp_path):
    from lock_holder import hold_in_another_process, stop

    model = oracle_model(toy)
    options = dict(splits=("test",), pose_config=CONFIG, subtype="all", num_workers=0, device="cpu", progress=False)
    shard0 = hold_in_another_process(tmp_path, shared=True)  # rank 0 of a manual split, still running
    try:
        summary = evaluate(model, toy, tmp_path, rank=1, world_size=2, **options)  # its partner runs beside it
        assert summary.solved == {"test.all": 3}
        for run in (
            lambda: evaluate(model, toy, tmp_path, **options),
            lambda: merge_shards(tmp_path, "box", "test", "all"),
        ):
            with pytest.raises(EvalError, match=rf"{tmp_path} is being written by process {shard0.pid} on .*shared"):
                run()
    finally:
        stop(shard0)
    whole = tmp_path / "whole"
    holder = hold_in_another_process(whole)  # a whole run: even a manual shard is refused
    try:
        with pytest.raises(EvalError, match=f"is being written by process {holder.pid} on "):
            evaluate(model, toy, whole, rank=1, world_size=2, **options)
    finally:
        stop(holder)


def test_a_full_disk_while_appending_predictions_names_the_file(toy, tmp_path, monkeypatch):
    """Issue 28: evaluate and infer reported a full disk as "No space left on device", no file named."""
    import errno

    from nemopose.eval import infer

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    model = oracle_model(toy)
    with pytest.raises(OSError, match=r"No space left on device: '.*test\.given\.rank0\.jsonl'") as info:
        evaluate(model, toy, tmp_path / "ev", splits=("test",), pose_config=CONFIG, num_workers=0, progress=False)
    assert info.value.errno == errno.ENOSPC and info.value.filename.endswith("test.given.rank0.jsonl")
    images = toy / "box" / "train" / "images"
    with pytest.raises(OSError, match=r"No space left on device: '.*poses\.jsonl'"):
        infer(model, images, tmp_path / "in", pose_config=PoseConfig(translation=True, steps=2), device="cpu")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank, world, port, root, out):
    os.environ.update(
        MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank)
    )
    torch.set_num_threads(1)
    summary = evaluate(
        oracle_model(root),
        root,
        out,
        splits=("test",),
        pose_config=CONFIG,
        subtype="given",
        batch_size=2,
        num_workers=0,
        device="cpu",
        progress=False,
    )
    (out / f"summary{rank}.json").write_text(
        json.dumps({"rank": summary.rank, "solved": summary.solved, "skipped": summary.skipped})
    )


def test_two_gloo_processes_shard_and_merge(toy, unsharded, tmp_path):
    out, _ = unsharded
    mp.start_processes(_worker, args=(2, _free_port(), toy, tmp_path), nprocs=2, join=True, start_method="spawn")
    _compare(_rows(tmp_path), _rows(out))
    assert not list((tmp_path / "predictions" / "box").glob("*.rank*.jsonl"))
    assert (tmp_path / "table.md").is_file()
    # every process reports the group's totals (the CLI prints rank 0's)
    for rank in (0, 1):
        summary = json.loads((tmp_path / f"summary{rank}.json").read_text())
        assert summary == {"rank": rank, "solved": {"test.given": 6}, "skipped": {"test.given": 0}}


def _refused_worker(rank, world, port, root, out):
    os.environ.update(
        MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank)
    )
    os.environ["NEMOPOSE_DIST_TIMEOUT"] = "0.5"  # a rank left waiting fails in 30 s instead of hanging the test
    torch.set_num_threads(1)
    try:
        evaluate(
            oracle_model(root),
            root,
            out,
            splits=("test",),
            pose_config=replace(CONFIG, steps=59),
            batch_size=2,
            num_workers=0,
            device="cpu",
            progress=False,
        )
        outcome = ["solved"]
    except Exception as err:
        outcome = [type(err).__name__, str(err)]
    (out / f"outcome{rank}.json").write_text(json.dumps(outcome))


def test_a_refusal_on_rank0_stops_every_process(toy, unsharded, tmp_path):
    """Rank 0 alone checks the folder's settings; when it refuses, rank 1 stops too."""
    out, _ = unsharded
    shutil.copytree(out / "predictions", tmp_path / "predictions")  # made with steps=60
    mp.start_processes(
        _refused_worker, args=(2, _free_port(), toy, tmp_path), nprocs=2, join=True, start_method="spawn"
    )
    kind0, msg0 = json.loads((tmp_path / "outcome0.json").read_text())
    kind1, msg1 = json.loads((tmp_path / "outcome1.json").read_text())
    assert kind0 == "EvalError" and "steps" in msg0
    assert kind1 == "PeerFailed" and msg1 == f"rank 0 failed: EvalError: {msg0}"


def _failing_worker(rank, world, port, root, out):
    import nemopose.eval.evaluation as evaluation_module

    os.environ.update(
        MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank)
    )
    os.environ["NEMOPOSE_DIST_TIMEOUT"] = "0.5"  # a rank left waiting fails in 30 s instead of hanging the test
    torch.set_num_threads(1)
    if rank == 1:  # rank 1 runs out of memory while solving its shard
        build = evaluation_module.build_solver

        def failing_solver(*args, **kwargs):
            solver = build(*args, **kwargs)
            solver.solve = lambda *a, **k: (_ for _ in ()).throw(RuntimeError("CUDA out of memory"))
            return solver

        evaluation_module.build_solver = failing_solver
    try:
        evaluate(
            oracle_model(root),
            root,
            out,
            splits=("test",),
            pose_config=CONFIG,
            batch_size=2,
            num_workers=0,
            device="cpu",
            progress=False,
        )
        outcome = ["solved"]
    except Exception as err:
        outcome = [type(err).__name__, str(err)]
    (out / f"outcome{rank}.json").write_text(json.dumps(outcome))


def test_a_failure_while_one_process_solves_stops_every_process(toy, tmp_path):
    mp.start_processes(
        _failing_worker, args=(2, _free_port(), toy, tmp_path), nprocs=2, join=True, start_method="spawn"
    )
    assert json.loads((tmp_path / "outcome1.json").read_text()) == ["RuntimeError", "CUDA out of memory"]
    assert json.loads((tmp_path / "outcome0.json").read_text()) == [
        "PeerFailed",
        "rank 1 failed: RuntimeError: CUDA out of memory",
    ]
    assert not (tmp_path / "predictions" / "box" / "test.given.jsonl").exists()  # nothing merged


def test_cli_evaluate_with_a_trained_checkpoint(tmp_path):
    from nemopose.engine import TrainConfig, train

    root = add_test_splits(write_toy_dataset(tmp_path / "toy", 4, num_subtypes=2), levels=(("test", 0),))
    cfg = TrainConfig(
        data=str(root),
        category="box",
        backbone="resnet18",
        pretrained="none",
        feature_dim=16,
        decoder_channels=(32, 16),
        batch_size=4,
        epochs=1,
        max_steps=1,
        num_workers=0,
        num_clutter=32,
        remove_near_pix=6.0,
        device="cpu",
        progress=False,
        checkpoint_every=0,
    )
    train(cfg, tmp_path / "run")
    args = [
        "evaluate",
        "--checkpoint",
        str(tmp_path / "run"),
        "--data",
        str(root),
        "--splits",
        "test",
        "--out",
        str(tmp_path / "out"),
        "--subtype",
        "both",
        "--init-samples",
        "6",
        "--steps",
        "3",
        "--batch-size",
        "2",
        "--num-workers",
        "0",
        "--device",
        "cpu",
        "--no-progress",
        "--name",
        "Tiny",
    ]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert "box test.given: solved 4, already done 0" in result.output
    rows = _rows(tmp_path / "out")
    assert len(rows) == 4 and all(0 <= r["error"] <= math.pi for r in rows)
    assert "| Tiny w/o subtype |" in (tmp_path / "out" / "table.md").read_text()
    # bad input: an unknown split is named, no traceback
    result = CliRunner().invoke(main, args[:5] + ["--splits", "test_L9"] + args[7:])
    assert result.exit_code != 0 and "test_L9" in result.output and "Traceback" not in result.output


def test_check_settings_refuses_any_changed_field_but_the_cosmetic_ones(tmp_path):
    def predicted(out):  # settings hold a folder once it has predictions
        (PredictionFolder(out, "car").path / "test.given.jsonl").write_text('{"id": "a"}\n')

    base = {"model": "A", "checkpoint": "/x/step_1.pt", "steps": 300}
    PredictionFolder(tmp_path, "car").check_settings(base)
    predicted(tmp_path)
    saved = PredictionFolder(tmp_path, "car").path / "settings.json"
    # the model name and the checkpoint's path may change, and are updated
    PredictionFolder(tmp_path, "car").check_settings({**base, "model": "B", "checkpoint": "/y/step_1.pt"})
    assert json.loads(saved.read_text())["model"] == "B"
    with pytest.raises(EvalError, match="field 'steps': 300 there, 100 now"):
        PredictionFolder(tmp_path, "car").check_settings({**base, "model": "B", "steps": 100})
    # a field only one side has is a change too
    with pytest.raises(EvalError, match="field 'lr'"):
        PredictionFolder(tmp_path, "car").check_settings({**base, "model": "B", "lr": 0.05})
    with pytest.raises(EvalError, match="field 'steps': 300 there, None now"):
        PredictionFolder(tmp_path, "car").check_settings({"model": "B", "checkpoint": "/y/step_1.pt"})
    # a nested setting is named by its path, not by the whole dict around it
    PredictionFolder(tmp_path / "nested", "car").check_settings({**base, "pose": {"lr": 0.05, "steps": 300}})
    predicted(tmp_path / "nested")
    with pytest.raises(EvalError, match=r"field 'pose.steps': 300 there, 100 now\)"):
        PredictionFolder(tmp_path / "nested", "car").check_settings({**base, "pose": {"lr": 0.05, "steps": 100}})


def test_what_counts_as_predictions(tmp_path):
    from nemopose.eval.store import prediction_files

    store = PredictionFolder(tmp_path, "car")
    folder = store.path
    folder.mkdir(parents=True)
    (folder / "test.given.jsonl").write_text("")  # an empty file is no prediction
    (folder / "notes.jsonl").write_text("x\n")  # nor is a file of another name
    assert not store.holds_predictions()
    (folder / "test_L1.all.rank3.jsonl").write_text('{"id": "a"}\n')  # a shard alone is
    assert store.holds_predictions() and store.holds_predictions("test_L1") and not store.holds_predictions("test")
    assert [(f.split, f.mode, f.rank) for f in prediction_files(folder)] == [
        ("test", "given", None),
        ("test_L1", "all", 3),
    ]
    # a split's name may hold dots: names are read from the right
    (folder / "test.v2.given.rank0.jsonl").write_text('{"id": "a"}\n')
    (folder / "test.v2.given.jsonl").write_text("")
    dotted = [(f.split, f.mode, f.rank) for f in prediction_files(folder) if f.split == "test.v2"]
    assert dotted == [("test.v2", "given", None), ("test.v2", "given", 0)] and store.holds_predictions("test.v2")


def test_split_and_category_lists_drop_repeats():
    from nemopose.cli import _names

    # `--splits "test, test"` once evaluated test twice and reported the second pass only
    assert _names(("test, test_L1", "test,", " test_L1")) == ("test", "test_L1")


def test_split_and_category_options_that_lead_out_of_their_folders_are_usage_errors(toy, tmp_path):
    common = ["--checkpoint", str(toy), "--data", str(toy), "--out", str(tmp_path / "out")]
    for args, flag in (
        (["evaluate", *common, "--splits", "test,../../x"], "--splits"),
        (["visualize", *common, "--split", "/etc"], "--split"),
        (["baseline", "evaluate", *common, "--splits", "test", "--category", "a/b"], "--category"),
        (
            ["prepare", "pascal3d", "--root", str(toy), "--out", str(tmp_path / "p"), "--categories", ".."],
            "--categories",
        ),
    ):
        result = CliRunner().invoke(main, args)
        assert result.exit_code == 2 and f"Invalid value for {flag}: " in result.output, (args, result.output)
        assert "is not a category or split name" in result.output
    assert not list(tmp_path.iterdir())
    with pytest.raises(EvalError, match="category: '../x' is not a category or split name"):
        PredictionFolder(tmp_path, "../x")


def test_prediction_files_that_are_not_utf8_name_the_line(tmp_path, caplog):
    path = tmp_path / "test.given.jsonl"
    path.write_bytes(b'{"id": "a"}\n\xff\n{"id": "b"}\n')
    with pytest.raises(EvalError, match=r"test.given.jsonl: line 2 is not UTF-8 text"):
        read_predictions(path)
    path.write_bytes(b'{"id": "a"}\n{"id": "b\xff')  # a torn last line, cut inside a character
    assert read_predictions(path) == [{"id": "a"}] and "ignoring a torn last line" in caplog.text


def test_a_folder_whose_predictions_were_edited_or_lost_their_settings_is_refused(toy, unsharded, tmp_path):
    from nemopose.pose import SolverInputError

    out, _ = unsharded
    run = lambda folder: evaluate(
        oracle_model(toy),
        toy,
        folder,
        splits=("test",),
        pose_config=CONFIG,
        num_workers=0,
        device="cpu",
        progress=False,
    )
    # a row whose error cannot be counted (missing, text, NaN) stops the tables, naming the file and the image
    for bad in ("drop", "x", float("nan"), 4.0):
        copy = tmp_path / f"bad-{bad}"
        shutil.copytree(out, copy)
        path = copy / "predictions" / "box" / "test.given.jsonl"
        rows = [json.loads(line) for line in path.read_text().splitlines()]
        if bad == "drop":
            del rows[0]["error"]
        else:
            rows[0]["error"] = bad
        path.write_text("".join(json.dumps(r) + "\n" for r in rows))
        with pytest.raises(
            EvalError, match=rf"test.given.jsonl: prediction '{rows[0]['id']}' has no rotation 'error' in \[0, pi\]"
        ):
            write_reports(copy)
    # a row of an image the split does not have would be counted: refused
    copy = tmp_path / "foreign"
    shutil.copytree(out, copy)
    path = copy / "predictions" / "box" / "test.given.jsonl"
    lines = path.read_text().splitlines()
    path.write_text("\n".join([lines[0].replace(json.loads(lines[0])["id"], "nosuch"), *lines[1:]]) + "\n")
    with pytest.raises(
        EvalError, match=r"holds predictions of ids that .*records.jsonl does not have \(first: 'nosuch'\)"
    ):
        run(copy)
    # predictions without their settings.json: what made them is unknown
    copy = tmp_path / "no-settings"
    shutil.copytree(out, copy)
    (copy / "predictions" / "box" / "settings.json").unlink()
    with pytest.raises(EvalError, match=r"holds predictions but no settings.json"):
        run(copy)
    # a baseline evaluated into a NeMo folder: the folder's kind is named, not a field of it
    with pytest.raises(
        EvalError,
        match=r"settings.json: this folder holds predictions of another kind of model "
        r"\(render-and-compare \(NeMo\), not classification\)",
    ):
        PredictionFolder(out, "box").check_settings(
            {"model": "Res18-Specific", "method": "classification", "device": "cpu"}
        )
    # records edited in place since the predictions were made: said so
    from nemopose.data.format import records_path, write_records

    data = shutil.copytree(toy, tmp_path / "data")
    quick = replace(CONFIG, init_samples=6, steps=2)
    evaluate(
        oracle_model(toy),
        data,
        tmp_path / "edited",
        splits=("test",),
        pose_config=quick,
        num_workers=0,
        device="cpu",
        progress=False,
    )
    records = read_records(records_path(data, "box", "test"))
    write_records(
        records_path(data, "box", "test"), [replace(records[0], azimuth=records[0].azimuth + 0.5)] + records[1:]
    )
    with pytest.raises(EvalError, match=r"made from another version of .*test/records.jsonl \(it changed since"):
        evaluate(
            oracle_model(toy),
            data,
            tmp_path / "edited",
            splits=("test",),
            pose_config=quick,
            num_workers=0,
            device="cpu",
            progress=False,
        )
    # an infinite step size is refused before it fills a folder with NaN poses
    with pytest.raises(SolverInputError, match=r"lr=inf"):
        PoseConfig(lr=float("inf"))


def test_a_folders_categories_must_share_their_settings_and_partial_rows_are_named(toy, unsharded, tmp_path, caplog):
    """The tables average a model's categories into one row, so one folder's categories
    must share every setting but their own checkpoints and devices; a row that averages
    fewer categories than the folder holds is named under the table."""
    out, _ = unsharded
    folder = tmp_path / "eval"
    shutil.copytree(out, folder)
    bus = folder / "predictions" / "bus"
    shutil.copytree(folder / "predictions" / "box", bus)
    for path in bus.glob("*.jsonl"):
        if ".all." in path.name:
            path.unlink()  # bus has no "w/o subtype" predictions
        else:
            path.write_text("".join(json.dumps({**row, "category": "bus"}) + "\n" for row in read_predictions(path)))
    settings = json.loads((bus / "settings.json").read_text())

    def bus_settings(**changes):
        (bus / "settings.json").write_text(json.dumps({**settings, **changes}))

    def run():
        return evaluate(
            oracle_model(toy),
            toy,
            folder,
            splits=("test", "test_L1"),
            pose_config=CONFIG,
            subtype="both",
            num_workers=0,
            device="cpu",
            progress=False,
        )

    bus_settings(pose={**settings["pose"], "steps": 5})  # an ablation evaluated into the main folder
    with pytest.raises(
        EvalError,
        match=r"bus/settings.json: this folder's bus predictions were made with other settings "
        r"\(field 'pose.steps': 5 there, 60 now for box\).*another --out",
    ):
        run()
    bus_settings(mesh_type="single_cuboid")
    with pytest.raises(EvalError, match=r"field 'mesh_type': 'single_cuboid' there, 'multi_cuboid' now"):
        run()
    # their own checkpoints, weights and devices may differ; another name only warns
    bus_settings(
        checkpoint="runs/bus/ckpt.pt",
        checkpoint_step=3,
        weights_sha256="0" * 64,
        pose={**settings["pose"], "device": "cuda", "backend": "torch"},
        model="NeMo",
    )
    caplog.set_level("WARNING", logger="nemopose")
    run()
    assert "this folder's bus predictions are named 'NeMo', these of box 'NeMo-MultiCuboid'" in caplog.text
    bus_settings(pose={**settings["pose"], "device": "cuda", "backend": "torch"})
    run()
    table = (folder / "table.md").read_text()
    # "w/o subtype" was run on box only: its cells say so; the main rows average both
    assert "These cells average fewer categories than the folder holds:" in table
    assert "- NeMo-MultiCuboid w/o subtype, L0 (test): box (of box, bus)" in table
    assert "- NeMo-MultiCuboid w/o subtype, L1 (test_L1): box (of box, bus)" in table
    assert "- NeMo-MultiCuboid, " not in table
    metrics = json.loads((folder / "metrics.json").read_text())
    assert (
        metrics["NeMo-MultiCuboid"]["test"]["mean"]["count"] == 2 * metrics["NeMo-MultiCuboid"]["test"]["box"]["count"]
    )
    # the folder as made by one category alone has no such note
    assert "fewer categories" not in (out / "table.md").read_text()


def test_nemopose_table_puts_several_folders_models_in_one_table(toy, unsharded, tmp_path):
    from nemopose.eval import combined_tables, read_metrics

    out, _ = unsharded
    baseline = tmp_path / "res18"
    baseline.mkdir()
    entry = lambda acc: {"count": 6, "acc_pi_6": acc, "acc_pi_18": acc / 2, "median_error_deg": 20.0}  # noqa: E731
    (baseline / "metrics.json").write_text(
        json.dumps(
            {
                "Res18-Specific": {
                    "test": {"box": entry(0.5), "mean": entry(0.5)},
                    "test_L1": {"box": entry(0.25), "mean": entry(0.25)},
                }
            }
        )
    )
    text = combined_tables([baseline, out], by_category="acc_pi_6")
    lines = text.splitlines()
    header = next(line for line in lines if line.startswith("| Model | Acc"))
    # the levels some model has: the toy data has test and test_L1 only
    assert "L1" in header and "L2" not in header and "L3" not in header
    rows = [
        line.split(" | ")[0].lstrip("| ")
        for line in lines
        if line.startswith("| ") and "Acc" not in line and "Model" not in line
    ]
    assert rows[:3] == ["Res18-Specific", "NeMo-MultiCuboid", "NeMo-MultiCuboid w/o subtype"]
    assert "| Res18-Specific | 50.0 | 25.0 | 25.0 | 12.5 | 20.0 | 20.0 |" in text
    ours = read_metrics(out)["NeMo-MultiCuboid"]["test"]["mean"]
    assert f"| NeMo-MultiCuboid | {100 * ours.acc_pi_6:.1f} |" in text
    assert "acc_pi_6 on test, per category:" in text and "| Model | box | Mean |" in text
    # one name in two folders: each row gets its folder's name
    again = tmp_path / "again"
    shutil.copytree(out, again)
    text = combined_tables([out, again])
    assert f"| NeMo-MultiCuboid ({out.name}) |" in text and "| NeMo-MultiCuboid (again) |" in text
    # two demo seeds' folders of the same name: the shortest path tail that tells them apart
    for seed in ("seed1", "seed2"):
        shutil.copytree(out, tmp_path / seed / "eval" / "nemo")
    text = combined_tables([tmp_path / "seed1" / "eval" / "nemo", tmp_path / "seed2" / "eval" / "nemo"])
    assert "| NeMo-MultiCuboid (seed1/eval/nemo) |" in text and "| NeMo-MultiCuboid (seed2/eval/nemo) |" in text
    # one folder given twice (another spelling) is one folder
    text = combined_tables([out, Path(f"{out}/"), out / ".." / out.name])
    assert "| NeMo-MultiCuboid |" in text and f"({out.name})" not in text
    # the command line, and malformed files named by file and entry
    result = CliRunner().invoke(main, ["table", str(baseline), str(out), "--out", str(tmp_path / "t" / "table1.md")])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "t" / "table1.md").read_text() in result.output
    (baseline / "metrics.json").write_text(
        json.dumps({"Res18-Specific": {"test": {"box": {"count": 6, "acc_pi_6": "x"}}}})
    )
    result = CliRunner().invoke(main, ["table", str(baseline)])
    assert (
        result.exit_code == 1
        and "metrics.json: Res18-Specific / test / box: expected an object with the fields" in result.output
    )
    result = CliRunner().invoke(main, ["table", str(tmp_path / "t")])
    assert result.exit_code == 1 and "metrics.json: no such file" in result.output


def test_an_empty_split_is_evaluated_with_a_warning(toy, tmp_path, caplog):
    from nemopose.data.format import read_manifest, write_manifest, write_records

    data = tmp_path / "data"
    shutil.copytree(toy, data)
    write_records(data / "box" / "test_L2" / "records.jsonl", [])  # e.g. an occlusion level whose list was missing
    manifest = read_manifest(data)
    info = manifest.categories["box"]
    write_manifest(data, replace(manifest, categories={"box": replace(info, splits={**info.splits, "test_L2": 0})}))
    caplog.set_level("WARNING", logger="nemopose")
    evaluate(
        oracle_model(toy),
        data,
        tmp_path / "out",
        splits=("test", "test_L2"),
        pose_config=replace(CONFIG, steps=0),
        num_workers=0,
        device="cpu",
        progress=False,
    )
    assert "test_L2/records.jsonl holds no records: split test_L2 of box has nothing to evaluate" in caplog.text


def test_a_refusal_for_another_categorys_settings_writes_nothing(tmp_path):
    """A manual shard (in_use=True) refused because another category differs must not
    leave its own settings.json behind: the corrected rerun would be refused by it."""
    bus = tmp_path / "predictions" / "bus"
    bus.mkdir(parents=True)
    (bus / "settings.json").write_text(json.dumps({"model": "NeMo", "pose": {"steps": 5}}))
    (bus / "test.given.jsonl").write_text('{"id": "a"}\n')
    with pytest.raises(
        EvalError, match=r"bus predictions were made with other settings \(field 'pose.steps': 5 there, 60 now"
    ):
        PredictionFolder(tmp_path, "box").check_settings({"model": "NeMo", "pose": {"steps": 60}}, in_use=True)
    assert not (tmp_path / "predictions" / "box" / "settings.json").exists()
    PredictionFolder(tmp_path, "box").check_settings(
        {"model": "NeMo", "pose": {"steps": 5}}, in_use=True
    )  # the corrected rerun
    assert json.loads((tmp_path / "predictions" / "box" / "settings.json").read_text())["pose"]["steps"] == 5
