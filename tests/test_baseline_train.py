"""Baseline training and evaluation end to end on tiny data: CLI smoke runs, exact
resume, the non-finite guard, general mode over two crop sizes, evaluation and its resume."""

import json
import math
import shutil
from dataclasses import replace

import pytest
import torch
from click.testing import CliRunner

import nemopose.baseline.train as train_module
from nemopose.baseline.binning import PoseBins
from nemopose.baseline.checkpoint import find_runs, load_baseline, load_baseline_checkpoint
from nemopose.baseline.config import BaselineConfig, load_baseline_config
from nemopose.baseline.evaluate import evaluate_baseline
from nemopose.baseline.model import InputLayout
from nemopose.baseline.train import train_baseline
from nemopose.cli import main
from nemopose.data import PreparedDataset
from nemopose.data.format import Manifest, read_manifest, read_records, records_path, write_manifest, write_records
from nemopose.engine.checkpoint import CheckpointError, list_checkpoints, save_checkpoint
from nemopose.engine.config import ConfigError
from nemopose.engine.toydata import write_toy_dataset
from nemopose.engine.trainer import NonFiniteLossError
from nemopose.eval import EvalError, read_predictions

SIZES = {"box": (32, 32), "wide": (32, 64)}


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    """Two toy categories with different crop sizes, 4 training images each, and test /
    test_L1 splits (copies of the training records at levels 0 / 1)."""
    root = tmp_path_factory.mktemp("toy2")
    categories = {}
    for seed, (name, size) in enumerate(SIZES.items()):
        write_toy_dataset(root, 4, crop_size=size, category=name, num_subtypes=1, target_vertices=30, seed=seed)
        info = read_manifest(root).categories[name]
        records = read_records(root / name / "train" / "records.jsonl")
        for split, level in (("test", 0), ("test_L1", 1)):
            write_records(root / name / split / "records.jsonl", [replace(r, level=level) for r in records])
        categories[name] = replace(info, splits={"train": 4, "test": 4, "test_L1": 4})
    write_manifest(root, Manifest(categories=categories, created={"tool": "test_baseline_train"}))
    return root


def tiny(root, **over) -> BaselineConfig:
    values = dict(
        data=str(root),
        mode="specific",
        categories=("box",),
        backbone="resnet18",
        pretrained="none",
        batch_size=2,
        epochs=50,
        lr=1e-3,
        num_workers=0,
        device="cpu",
        progress=False,
        log_every=1,
        checkpoint_every=0,
        checkpoint_epochs=1,
    )
    values.update(over)
    return BaselineConfig(**values)


def assert_rows_close(rows, expected):
    assert len(rows) == len(expected)
    for row, ref in zip(rows, expected):
        assert row.keys() == ref.keys()
        for key, value in ref.items():
            if isinstance(value, float) or (isinstance(value, list) and value and isinstance(value[0], float)):
                assert row[key] == pytest.approx(value, abs=1e-5), key
            else:
                assert row[key] == value, key


def read_metrics(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def specific_runs(toy, tmp_path_factory):
    """``baseline train --mode specific`` over both categories, two steps each (CLI)."""
    out = tmp_path_factory.mktemp("specific")
    args = [
        "baseline",
        "train",
        "--data",
        str(toy),
        "--mode",
        "specific",
        "--category",
        "box,wide",
        "--backbone",
        "resnet18",
    ]
    args += ["--pretrained", "none", "--out", str(out), "--max-steps", "2", "--batch-size", "2", "--device", "cpu"]
    args += ["--num-workers", "1", "--log-every", "1", "--no-progress", "--deterministic"]
    steps_deterministic = []
    original = train_module.BaselineTrainer.train_step

    def spy(self, *a, **k):
        steps_deterministic.append((torch.are_deterministic_algorithms_enabled(), torch.backends.cudnn.deterministic))
        return original(self, *a, **k)

    train_module.BaselineTrainer.train_step = spy
    try:
        result = CliRunner().invoke(main, args)
    finally:
        train_module.BaselineTrainer.train_step = original
    assert steps_deterministic == [(True, True)] * 4 and not torch.are_deterministic_algorithms_enabled()
    return out, args, result


def test_cli_smoke_run_of_two_iterations_writes_a_complete_run(specific_runs):
    out, args, result = specific_runs
    assert result.exit_code == 0, result.output
    assert result.output.count("finished at step 2;") == 2
    for cat in SIZES:
        run = out / cat
        config = load_baseline_config(run)
        assert (config.mode, config.categories, config.backbone, config.max_steps, config.batch_size) == (
            "specific",
            (cat,),
            "resnet18",
            2,
            2,
        )
        assert config.deterministic  # --deterministic (held during the steps: the fixture checks)
        metrics = read_metrics(run)
        assert [m["step"] for m in metrics] == [1, 2]
        for m in metrics:
            parts = m["loss_azimuth"] + m["loss_elevation"] + m["loss_theta"]
            assert m["loss"] == pytest.approx(parts) and math.isfinite(m["loss"]) and m["loss"] > 0
            assert all(0.0 <= m[f"acc_{n}"] <= 1.0 for n in ("azimuth", "elevation", "theta"))
        # 4 images / batch 2: step 2 ends epoch 0 and the run -> one checkpoint at step 2
        assert [p.name for p in list_checkpoints(run)] == ["step_00000002.pt"]
        model = load_baseline(run)
        assert (model.mode, model.categories, model.step, model.bins.counts) == ("specific", [cat], 2, (24, 12, 24))
        assert model.layout.canvas == SIZES[cat]
        assert not model.model.training and model.config == config
    # a second run into the same folder must not silently overwrite it
    again = CliRunner().invoke(main, args)
    assert again.exit_code != 0 and "already holds checkpoints" in again.output


def _same_state(a, b):
    assert a.keys() == b.keys()
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    sa, sb = a["optimizer"]["state"], b["optimizer"]["state"]
    assert sa.keys() == sb.keys()
    for p in sa:
        for k in sa[p]:
            assert torch.equal(torch.as_tensor(sa[p][k]), torch.as_tensor(sb[p][k])), (p, k)


@pytest.fixture(scope="module")
def general_runs(toy, tmp_path_factory):
    """General mode over both crop sizes with augmentation and a cosine schedule: 4 steps
    straight (CLI), and 2 steps + resume to 4 (library)."""
    root = tmp_path_factory.mktemp("general")
    straight, split = root / "straight", root / "split"
    args = [
        "baseline",
        "train",
        "--data",
        str(toy),
        "--mode",
        "general",
        "--category",
        "box,wide",
        "--backbone",
        "resnet18",
    ]
    args += [
        "--pretrained",
        "none",
        "--out",
        str(straight),
        "--max-steps",
        "4",
        "--batch-size",
        "4",
        "--device",
        "cpu",
        "--lr",
        "1e-3",
    ]
    args += [
        "--num-workers",
        "0",
        "--no-progress",
        "--augment",
        "photometric",
        "--lr-schedule",
        "cosine",
        "--epochs",
        "3",
    ]
    args += ["--log-every", "1", "--checkpoint-every", "0", "--input-scale", "1", "--occluder-patches", "0.5"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    cfg = load_baseline_config(straight / "general")
    assert cfg.occluder_patches == 0.5
    train_baseline(replace(cfg, max_steps=2), split)
    with open(split / "metrics.jsonl", "a") as f:  # a run killed after logging step 3, before its checkpoint
        f.write(json.dumps({"step": 3, "loss": 123.0}) + "\n" + '{"step": 4, "lo')
    (split / "checkpoints" / ".step_00000003.pt.k1ll3d.tmp").write_bytes(b"a checkpoint write cut short")
    resumed = train_baseline(cfg, split, resume=True)
    assert not list((split / "checkpoints").glob("*.tmp"))  # removed on resume
    return straight, split, resumed, cfg


def test_occluder_patches_change_images_not_labels(toy):
    datasets = [PreparedDataset(toy, "box", "train", mesh_type=None)]
    layout, bins = InputLayout.build({"box": SIZES["box"]}), PoseBins.default()
    plain = train_module.BaselineSamples(datasets, layout, bins, seed=0)
    occluded = train_module.BaselineSamples(datasets, layout, bins, seed=0, occluder_patches=1.0)
    for i in range(len(plain)):
        a, b = plain[(0, i)], occluded[(0, i)]
        assert torch.equal(a["labels"], b["labels"]) and not torch.equal(a["image"], b["image"])
        assert torch.equal(occluded[(0, i)]["image"], b["image"])
    with pytest.raises(ConfigError, match="occluder_patches"):
        BaselineConfig(occluder_patches=1.5)


def test_resume_continues_exactly(general_runs):
    straight, split, resumed, cfg = general_runs
    assert resumed.step == 4
    a, b = load_baseline_checkpoint(straight / "general"), load_baseline_checkpoint(split)
    assert a["step"] == b["step"] == 4 and a["epoch"] == 2
    _same_state(a, b)
    ma, mb = read_metrics(straight / "general"), read_metrics(split)
    assert [m["step"] for m in mb] == [1, 2, 3, 4]
    for x, y in zip(ma, mb):
        assert (x["loss"], x["lr"], x["acc_azimuth"]) == (y["loss"], y["lr"], y["acc_azimuth"])
    # the cosine spans the planned 3 epochs (6 steps), whatever max_steps stopped a run at
    assert [m["lr"] for m in ma] == pytest.approx([1e-3 * (1 + math.cos(math.pi * s / 6)) / 2 for s in range(4)])
    # a finished run resumes to nothing; changed settings are refused
    assert train_baseline(cfg, split, resume=True).step == 4
    with pytest.raises(ConfigError, match="cannot resume .* lr"):
        train_baseline(replace(cfg, max_steps=6, lr=0.5), split, resume=True)


def test_nonfinite_loss_stops_naming_the_step(toy, tmp_path, monkeypatch):
    original = train_module.BaselineSamples.__getitem__

    def poisoned(self, key):
        sample = original(self, key)
        if key[0] == 1:  # every image of epoch 1 (the step-2 batch)
            sample["image"] = torch.full_like(sample["image"], float("nan"))
        return sample

    monkeypatch.setattr(train_module.BaselineSamples, "__getitem__", poisoned)
    run = tmp_path / "nan"
    with pytest.raises(NonFiniteLossError, match="step 2 .*epoch 1.*step_00000001.pt") as info:
        train_baseline(tiny(toy, batch_size=4, max_steps=3), run)
    assert (info.value.step, info.value.epoch) == (2, 1)
    state = load_baseline_checkpoint(run)
    assert state["step"] == 1 and all(torch.isfinite(v).all() for v in state["model"].values() if v.is_floating_point())


def test_training_fits_a_fixed_batch(toy, tmp_path):
    # 4 images, one batch per step: the summed cross-entropy must drop far below its start
    result = train_baseline(tiny(toy, batch_size=4, max_steps=4, lr=5e-3, lr_schedule="constant"), tmp_path / "fit")
    metrics = read_metrics(tmp_path / "fit")
    assert metrics[0]["loss"] > math.log(24) + math.log(12) + math.log(24) - 2.0  # near chance at the start
    assert metrics[-1]["loss"] < 0.1 * metrics[0]["loss"]
    assert all(metrics[-1][f"acc_{n}"] == 1.0 for n in ("azimuth", "elevation", "theta"))
    assert result.step == 4


def test_general_mode_trains_one_network_over_two_crop_sizes(general_runs):
    [path] = find_runs(general_runs[0])
    assert path.parent.parent.name == "general"
    model = load_baseline(path)
    assert model.mode == "general" and model.categories == ["box", "wide"]
    assert model.layout.canvas == (32, 64)
    assert model.layout.placement("box") == (0, 16, 32, 32) and model.layout.placement("wide") == (0, 0, 32, 64)
    state = load_baseline_checkpoint(path)
    assert state["num_samples"] == 8 and state["steps_per_epoch"] == 2


def test_evaluate_writes_predictions_and_metrics_and_resumes(toy, general_runs, tmp_path):
    general_run = general_runs[0]
    out = tmp_path / "eval"
    args = ["baseline", "evaluate", "--checkpoint", str(general_run), "--data", str(toy), "--splits", "test,test_L1"]
    args += ["--out", str(out), "--device", "cpu", "--num-workers", "0", "--no-progress", "--batch-size", "3"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert "box test: predicted 4, already done 0" in result.output
    model = load_baseline(general_run / "general")
    for cat in SIZES:
        for split, level in (("test", 0), ("test_L1", 1)):
            rows = read_predictions(out / "predictions" / cat / f"{split}.classify.jsonl")
            dataset = PreparedDataset(toy, cat, split, mesh_type=None)
            assert [r["id"] for r in rows] == [r.id for r in dataset.records]
            for row, rec in zip(rows, dataset.records):
                assert row["category"] == cat and row["split"] == split and row["level"] == level
                assert 0 <= row["azimuth"] < 2 * math.pi and -math.pi / 2 <= row["elevation"] <= math.pi / 2
                assert -math.pi < row["theta"] <= math.pi
                assert 0 <= row["error"] <= math.pi and row["error_deg"] == pytest.approx(math.degrees(row["error"]))
                assert (
                    row["gt_azimuth"] == pytest.approx(rec.azimuth)
                    and row["gt_bins"]
                    == model.bins.labels(
                        torch.tensor([rec.azimuth]), torch.tensor([rec.elevation]), torch.tensor([rec.theta])
                    )[0].tolist()
                )
                # bin centres: the predicted angles are exactly the centres of the predicted bins
                assert row["azimuth"] == pytest.approx(float(model.bins.azimuth.centre(torch.tensor(row["bins"][0]))))
                assert all(0 < c <= 1 for c in row["confidence"])
        settings = json.loads((out / "predictions" / cat / "settings.json").read_text())
        assert (
            settings["model"] == "Res18-General"
            and settings["refine"] == "none"
            and settings["device"] == "cpu"
            and len(settings["weights_sha256"]) == 64
        )
    metrics = json.loads((out / "metrics.json").read_text())
    table = metrics["Res18-General"]
    for split in ("test", "test_L1"):
        for cat in ("box", "wide", "mean"):
            m = table[split][cat]
            assert m["count"] == (8 if cat == "mean" else 4)
            assert 0 <= m["acc_pi_18"] <= m["acc_pi_6"] <= 1 and 0 <= m["median_error_deg"] <= 180
    assert "Res18-General" in (out / "table.md").read_text()

    # resume: delete the last two rows of one file (a run killed mid-split); a rerun fills them in
    path = out / "predictions" / "wide" / "test.classify.jsonl"
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:2]) + "\n")
    again = CliRunner().invoke(main, args)
    assert again.exit_code == 0, again.output
    assert (
        "wide test: predicted 2, already done 2" in again.output
        and "box test: predicted 0, already done 4" in again.output
    )
    # the same rows again (up to float noise: the refilled images ran in a smaller batch)
    assert_rows_close(read_predictions(path), [json.loads(line) for line in lines])
    again_metrics = json.loads((out / "metrics.json").read_text())
    assert again_metrics["Res18-General"]["test"]["wide"] == pytest.approx(
        metrics["Res18-General"]["test"]["wide"], abs=1e-6
    )

    # other decoding into the same folder is refused; into its own folder it works
    soft = CliRunner().invoke(main, args + ["--refine", "soft"])
    assert soft.exit_code != 0 and "other settings" in soft.output and "refine" in soft.output
    summary = evaluate_baseline(
        general_run,
        toy,
        tmp_path / "soft",
        splits=("test",),
        refine="soft",
        categories=["wide"],
        device="cpu",
        num_workers=0,
        progress=False,
    )
    assert summary.solved == {"wide test": 4}
    soft_rows = read_predictions(tmp_path / "soft" / "predictions" / "wide" / "test.classify.jsonl")
    hard_rows = read_predictions(path)
    for s, h in zip(soft_rows, hard_rows):
        assert s["bins"] == h["bins"]  # same arg-max bins; soft moves within them
        width = 2 * math.pi / 24
        d = abs((s["azimuth"] - h["azimuth"] + math.pi) % (2 * math.pi) - math.pi)
        assert d <= width / 2 + 1e-9
    assert "Res18-General (soft)" in json.loads((tmp_path / "soft" / "metrics.json").read_text())


def test_evaluate_specific_runs_of_an_output_folder(toy, specific_runs, tmp_path):
    out = specific_runs[0]
    summary = evaluate_baseline(
        out, toy, tmp_path / "eval", splits=("test",), device="cpu", num_workers=0, progress=False
    )
    assert summary.solved == {"box test": 4, "wide test": 4}
    metrics = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert metrics["Res18-Specific"]["test"]["mean"]["count"] == 8
    # a damaged checkpoint names the file and field
    state = {k: v for k, v in load_baseline_checkpoint(out / "box").items() if k != "path"}
    bad = save_checkpoint(
        tmp_path / "bad.pt", {**state, "bins": {**state["bins"], "azimuth": {**state["bins"]["azimuth"], "count": 0}}}
    )
    with pytest.raises(CheckpointError, match="bad.pt, field bins.azimuth: bin count"):
        load_baseline(bad)
    other = save_checkpoint(tmp_path / "other.pt", {**state, "bins": PoseBins.default(12, 12, 24).to_json()})
    with pytest.raises(CheckpointError, match="other.pt: weights do not fit"):
        load_baseline(other)
    with pytest.raises(EvalError, match="knows category 'bus'"):
        evaluate_baseline(
            out, toy, tmp_path / "eval2", splits=("test",), categories=["bus"], device="cpu", progress=False
        )
    with pytest.raises(EvalError, match="test_L3"):
        evaluate_baseline(out, toy, tmp_path / "eval3", splits=("test_L3",), device="cpu", progress=False)
    # every category's splits are opened before any is predicted
    with pytest.raises(EvalError, match="no split 'test_L9'"):
        evaluate_baseline(out, toy, tmp_path / "eval4", splits=("test", "test_L9"), device="cpu", progress=False)
    assert not list((tmp_path / "eval4").rglob("*.jsonl"))
    # predictions of other records (ids recur across datasets) are not resumed into
    other = shutil.copytree(toy, tmp_path / "other")
    records = read_records(records_path(other, "wide", "test"))
    write_records(records_path(other, "wide", "test"), records[::-1])
    with pytest.raises(
        EvalError, match=r"wide.data\.json: the 'test' predictions in this folder were made from other records"
    ):
        evaluate_baseline(out, other, tmp_path / "eval", splits=("test",), device="cpu", num_workers=0, progress=False)


def test_baseline_evaluate_and_train_refuse_a_folder_another_process_writes(toy, specific_runs, tmp_path):
    from lock_holder import hold_in_another_process, stop

    out = specific_runs[0]
    holder = hold_in_another_process(tmp_path / "eval")
    try:
        with pytest.raises(EvalError, match=rf"eval is being written by process {holder.pid} on "):
            evaluate_baseline(out, toy, tmp_path / "eval", splits=("test",), device="cpu", progress=False)
    finally:
        stop(holder)
    holder = hold_in_another_process(tmp_path / "runs" / "box")
    try:
        with pytest.raises(ConfigError, match=rf"box is being trained into by process {holder.pid} on "):
            train_baseline(tiny(toy, max_steps=1), tmp_path / "runs" / "box")
    finally:
        stop(holder)


def test_a_category_that_leads_out_of_the_folder_is_refused_and_nothing_is_written_there(toy, tmp_path):
    """The attack of issue 28: a manifest category "../../x" made the run folders
    ``OUT/<category>`` land outside --out."""
    data = shutil.copytree(toy, tmp_path / "data")
    manifest = json.loads((data / "manifest.json").read_text())
    manifest["categories"]["../../escaped_r28"] = manifest["categories"].pop("box")
    (data / "manifest.json").write_text(json.dumps(manifest))
    out = tmp_path / "a" / "out"
    args = ["baseline", "train", "--data", str(data), "--mode", "specific", "--out", str(out), "--max-steps", "1"]
    result = CliRunner().invoke(main, [*args, "--backbone", "resnet18", "--pretrained", "none", "--device", "cpu"])
    assert result.exit_code == 1 and "manifest.json, field 'categories': '../../escaped_r28' is not" in result.output
    assert not (tmp_path / "escaped_r28").exists() and not out.exists()
    result = CliRunner().invoke(main, [*args, "--category", "../../escaped_r28"])  # as an option: a usage error
    assert result.exit_code == 2 and "Invalid value for --category: '../../escaped_r28' is not" in result.output
    with pytest.raises(ConfigError, match=r"BaselineConfig.categories \(--category\): '../x' is not"):
        tiny(toy, categories=("../x",))


def test_a_corrupt_baseline_checkpoint_is_refused_naming_the_tensor(specific_runs, tmp_path):
    state = {k: v for k, v in load_baseline_checkpoint(specific_runs[0] / "box").items() if k != "path"}
    assert set(state["tensor_sha256"]) >= {f"model.{k}" for k in state["model"]}  # written with checksums
    name = next(k for k, v in state["model"].items() if v.is_floating_point())
    broken = state["model"][name].clone()
    broken.view(-1)[0] = float("nan")
    path = save_checkpoint(tmp_path / "nan.pt", {**state, "model": {**state["model"], name: broken}})
    with pytest.raises(CheckpointError, match=rf"nan.pt: tensor 'model.{name}' holds non-finite values"):
        load_baseline(path)
    torch.save({**state, "model": {**state["model"], name: broken}}, tmp_path / "changed.pt")  # old checksums
    with pytest.raises(CheckpointError, match=rf"changed.pt: tensor 'model.{name}' differs from the checksum"):
        load_baseline(tmp_path / "changed.pt")


def test_cli_errors_are_clear(toy, tmp_path):
    args = [
        "baseline",
        "train",
        "--data",
        str(toy),
        "--mode",
        "specific",
        "--category",
        "bus",
        "--backbone",
        "resnet18",
    ]
    args += [
        "--pretrained",
        "none",
        "--out",
        str(tmp_path / "x"),
        "--max-steps",
        "1",
        "--device",
        "cpu",
        "--no-progress",
    ]
    result = CliRunner().invoke(main, args)
    assert result.exit_code != 0 and "manifest.json" in result.output and "bus" in result.output
    assert "Traceback" not in result.output
    result = CliRunner().invoke(
        main, ["baseline", "evaluate", "--checkpoint", str(tmp_path), "--data", str(toy), "--out", str(tmp_path / "o")]
    )
    assert result.exit_code != 0 and "no checkpoint" in result.output
    small = [a if a != "bus" else "box" for a in args] + ["--input-scale", "0.01"]
    result = CliRunner().invoke(main, small)
    assert result.exit_code == 1 and isinstance(result.exception, SystemExit), result.exception
    assert "Error: the network input 0x0 is smaller than 32 pixels (raise --input-scale)" in result.output


def test_progress_false_silences_every_bar(toy, tmp_path, capfd):
    for progress in (False, True):
        capfd.readouterr()
        train_baseline(tiny(toy, max_steps=1, progress=progress), tmp_path / f"run-{progress}")
        err = capfd.readouterr().err
        assert ("step" in err) if progress else err == ""


def test_an_unknown_split_is_refused_before_the_run_folder_is_made(toy, tmp_path):
    from nemopose.baseline.train import BaselineTrainer
    from nemopose.data import PreparedFormatError

    with pytest.raises(PreparedFormatError, match="has no split 'nope'"):
        BaselineTrainer(tiny(toy, split="nope"), tmp_path / "run")
    assert not (tmp_path / "run").exists()
