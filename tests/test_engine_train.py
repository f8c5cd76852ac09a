"""The training loop end to end on tiny data: CLI smoke run, exact resume, NaN guard, learning."""

import json
import os
import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch
from click.testing import CliRunner

import nemopose.engine.trainer as trainer_module
from nemopose.cli import main
from nemopose.data import PreparedDataset
from nemopose.engine import ConfigError, TrainConfig, load_config
from nemopose.engine.checkpoint import (
    CheckpointError,
    latest_checkpoint,
    list_checkpoints,
    load_checkpoint,
    load_for_inference,
)
from nemopose.engine.diagnostics import vertex_retrieval
from nemopose.engine.toydata import write_toy_dataset
from nemopose.engine.trainer import NonFiniteLossError, Trainer, train


@pytest.fixture(scope="module")
def toy_root(tmp_path_factory):
    """8 coloured-box images of 64 x 64, two subtypes."""
    return write_toy_dataset(tmp_path_factory.mktemp("toy"), 8, num_subtypes=2)


def tiny(root, **over) -> TrainConfig:
    """A ResNet18 with a narrow decoder and small banks: fast on a CPU."""
    values = dict(
        data=str(root),
        category="box",
        backbone="resnet18",
        pretrained="none",
        feature_dim=16,
        decoder_channels=(32, 16),
        batch_size=4,
        epochs=100,
        num_workers=0,
        num_clutter=32,
        remove_near_pix=6.0,
        device="cpu",
        progress=False,
        log_every=1,
        checkpoint_every=0,
    )
    values.update(over)
    return TrainConfig(**values)


def read_metrics(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_cli_smoke_run_of_two_iterations_writes_a_complete_run(toy_root, tmp_path):
    run = tmp_path / "run"
    args = ["train", "--preset", "cpu-quick", "--data", str(toy_root), "--category", "box", "--mesh", "multi_cuboid"]
    args += ["--out", str(run), "--max-steps", "2", "--batch-size", "2", "--num-workers", "1", "--no-progress"]
    args += ["--feature-dim", "16", "--decoder-channels", "32,16", "--num-clutter", "32", "--remove-near-pix", "6"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert "finished at step 2;" in result.output

    config = load_config(run)
    assert (config.backbone, config.batch_size, config.max_steps, config.decoder_channels) == (
        "resnet18",
        2,
        2,
        (32, 16),
    )
    metrics = read_metrics(run)
    assert [m["step"] for m in metrics] == [1, 2]
    for m in metrics:
        assert set(m) >= {"step", "epoch", "loss", "contrastive", "clutter_reg", "lr", "images_per_s"}
        assert all(isinstance(m[k], float) and m[k] == m[k] for k in ("loss", "contrastive", "lr", "images_per_s"))
        assert m["loss"] == pytest.approx(m["contrastive"] + 0.1 * m["clutter_reg"])
    assert latest_checkpoint(run).name == "step_00000002.pt"

    # the checkpoint alone is enough for inference
    model = load_for_inference(run)
    dataset = PreparedDataset(toy_root, "box", "train", mesh_type="multi_cuboid")
    assert (model.category, model.mesh_type, model.crop_size, model.step) == ("box", "multi_cuboid", (64, 64), 2)
    assert model.config == config and not model.extractor.training
    assert len(model.meshes) == 2
    for mesh, ref in zip(model.meshes, dataset.meshes()):
        assert torch.equal(mesh.vertices, ref.vertices) and torch.equal(mesh.faces, ref.faces)
    assert model.mesh_model.num_vertices.tolist() == [m.num_vertices for m in dataset.meshes()]
    # the training images' camera, which `infer` assumes for plain images
    assert model.camera == (
        pytest.approx(float(np.median([r.focal for r in dataset.records]))),
        pytest.approx(float(np.median([r.viewport for r in dataset.records]))),
    )
    # and their object size, to which infer frames a given box
    sizes = [((r.box[2] - r.box[0]) * (r.box[3] - r.box[1])) ** 0.5 for r in dataset.records]
    assert model.object_size == pytest.approx(float(np.median(sizes))) and 0 < model.object_size < 64
    with torch.no_grad():
        features = model.extractor(dataset[0]["image"][None])
    assert features.shape == (1, 16, 8, 8)
    assert torch.allclose(features.norm(dim=1), torch.ones(1, 8, 8), atol=1e-5)


def _same_state(a: dict, b: dict) -> None:
    for key in ("extractor", "banks"):
        assert a[key].keys() == b[key].keys()
        for name in a[key]:
            assert torch.equal(a[key][name], b[key][name]), f"{key}.{name}"
    sa, sb = a["optimizer"]["state"], b["optimizer"]["state"]
    assert sa.keys() == sb.keys()
    for p in sa:
        for name in sa[p]:
            assert torch.equal(torch.as_tensor(sa[p][name]), torch.as_tensor(sb[p][name])), f"optimizer {p} {name}"


def test_resume_continues_exactly(toy_root, tmp_path):
    # 8 images, batch 3 -> 2 steps per epoch (2 images left out); uneven accumulation
    # chunks (1 + 2 images), augmentation and a step schedule are on, so every stream
    # that could drift is exercised.
    cfg = tiny(
        toy_root,
        batch_size=3,
        accumulation_steps=2,
        augment="photometric",
        lr=1e-3,
        lr_schedule="step",
        lr_milestones=(1,),
    )
    straight = tmp_path / "straight"
    train(replace(cfg, max_steps=4, checkpoint_epochs=0), straight)  # checkpoint settings do not change results

    split = tmp_path / "split"
    train(replace(cfg, max_steps=1), split)
    # a run killed after logging step 2 but before its next checkpoint, and killed once
    # more while writing a checkpoint
    with open(split / "metrics.jsonl", "a") as f:
        f.write(json.dumps({"step": 2, "loss": 123.0}) + "\n" + '{"step": 3, "lo')
    partial = split / "checkpoints" / ".step_00000002.pt.k1ll3d.tmp"
    partial.write_bytes(b"half a checkpoint")
    result = train(replace(cfg, max_steps=4), split, resume=True)
    assert result.step == 4
    assert not partial.exists() and not list((split / "checkpoints").glob("*.tmp"))

    a, b = load_checkpoint(straight), load_checkpoint(split)
    assert a["step"] == b["step"] == 4 and a["epoch"] == 2
    _same_state(a, b)
    ma, mb = read_metrics(straight), read_metrics(split)
    assert [m["step"] for m in mb] == [1, 2, 3, 4]
    # the resumed run's clock goes on from its checkpoint's, as its checkpoints do
    clock = [m["elapsed_s"] for m in mb]
    assert all(0 < x < y for x, y in zip(clock, clock[1:])), clock
    assert b["elapsed_s"] >= clock[-1] > load_checkpoint(split / "checkpoints" / "step_00000002.pt")["elapsed_s"] > 0
    for x, y in zip(ma, mb):
        assert (x["loss"], x["lr"]) == (y["loss"], y["lr"])
    assert [m["lr"] for m in ma] == pytest.approx([1e-3, 1e-3, 2e-4, 2e-4])
    # the end of the first run, the epoch end and the end wrote checkpoints; the newest two are kept
    assert [p.name for p in list_checkpoints(split)] == ["step_00000002.pt", "step_00000004.pt"]
    assert [p.name for p in list_checkpoints(straight)] == ["step_00000004.pt"]


def _determinism_state():
    return (
        torch.are_deterministic_algorithms_enabled(),
        torch.is_deterministic_algorithms_warn_only_enabled(),
        torch.backends.cudnn.deterministic,
        torch.backends.cudnn.benchmark,
    )


def test_deterministic_mode_holds_during_the_steps_and_repeats_a_run_on_each_device(
    toy_root, tmp_path, device, monkeypatch
):
    # --deterministic: deterministic torch ops (warn-only) and cuDNN for the steps, the
    # process-wide settings restored after; on CUDA two runs then agree bit for bit
    monkeypatch.setenv("CUBLAS_WORKSPACE_CONFIG", "")
    monkeypatch.delenv("CUBLAS_WORKSPACE_CONFIG")  # restored (absent) after the test
    seen = []
    original = Trainer.train_step

    def spy(self, *args, **kwargs):
        seen.append(_determinism_state())
        return original(self, *args, **kwargs)

    monkeypatch.setattr(Trainer, "train_step", spy)
    before = _determinism_state()
    cfg = tiny(toy_root, device=device.type, deterministic=True, lr=1e-3, max_steps=2)
    first, second = tmp_path / "first", tmp_path / "second"
    train(cfg, first)
    train(cfg, second)
    assert seen == [(True, True, True, False)] * 4
    assert _determinism_state() == before
    assert os.environ["CUBLAS_WORKSPACE_CONFIG"] == ":4096:8"
    assert load_config(first).deterministic is True
    _same_state(load_checkpoint(first), load_checkpoint(second))
    # a runtime field: a resumed run may turn it off
    seen.clear()
    assert train(replace(cfg, deterministic=False, max_steps=3), first, resume=True).step == 3
    # (on CUDA a run without --deterministic benchmarks cuDNN: the fourth field is then True)
    assert [state[:3] for state in seen] == [before[:3]] and load_config(first).deterministic is False


def test_training_with_float16_amp_on_each_device_resumes(toy_root, tmp_path, device):
    # on CUDA: autocast, the GradScaler and its checkpointed state; on the CPU --amp is
    # ignored (with a warning) and the run is exact
    cfg = tiny(toy_root, device=device.type, amp=True, amp_dtype="float16", lr=1e-3)
    straight, split = tmp_path / "straight", tmp_path / "split"
    train(replace(cfg, max_steps=3), straight)
    train(replace(cfg, max_steps=2), split)
    assert train(replace(cfg, max_steps=3), split, resume=True).step == 3
    a, b = load_checkpoint(straight), load_checkpoint(split)
    assert a["step"] == b["step"] == 3
    assert bool(a.get("scaler")) == bool(b.get("scaler")) == (device.type == "cuda")
    la, lb = ([m["loss"] for m in read_metrics(run)] for run in (straight, split))
    assert all(np.isfinite(la)) and len(la) == len(lb) == 3
    # cuDNN picks its algorithms per run, so CUDA agrees to rounding, not bit for bit
    assert lb == (la if device.type == "cpu" else pytest.approx(la, rel=1e-2))


def test_bfloat16_is_flagged_on_gpus_without_it(monkeypatch):
    from nemopose.engine.trainer import slow_bfloat16

    monkeypatch.setattr(torch.cuda, "get_device_name", lambda device: "Tesla T4")
    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device: (7, 5))
    assert slow_bfloat16(torch.device("cuda", 0)) == "Tesla T4 (compute capability 7.5) has no native bfloat16"
    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device: (9, 0))
    assert slow_bfloat16(torch.device("cuda", 0)) is None
    assert slow_bfloat16(torch.device("cpu")) is None


def test_nonfinite_loss_stops_naming_the_step(toy_root, tmp_path, monkeypatch):
    calls = {"n": 0}
    real_loss = trainer_module.contrastive_loss

    def poisoned(*args, **kwargs):
        out = real_loss(*args, **kwargs)
        calls["n"] += 1
        if calls["n"] == 3:  # the third step's loss
            out.contrastive = out.contrastive * float("nan")
            out.loss = out.contrastive + out.clutter_reg
        return out

    monkeypatch.setattr(trainer_module, "contrastive_loss", poisoned)
    run = tmp_path / "run"
    cfg = tiny(toy_root, checkpoint_every=1, max_steps=4)
    with pytest.raises(NonFiniteLossError, match=r"step 3 \(epoch 1\)") as info:
        train(cfg, run)
    assert info.value.step == 3 and "float16" not in str(info.value)
    state = load_checkpoint(run)  # the last good step is on disk, finite
    assert state["step"] == 2
    assert all(bool(torch.isfinite(v).all()) for v in state["extractor"].values() if v.is_floating_point())
    assert [m["step"] for m in read_metrics(run)] == [1, 2]
    monkeypatch.undo()

    # under a gradient scaler (float16 autocast, CUDA only) the message says what to try
    monkeypatch.setattr(trainer_module, "contrastive_loss", poisoned)
    calls["n"] = 0
    scaled = Trainer(replace(cfg, max_steps=3), tmp_path / "scaled")
    scaled.scaler = torch.amp.GradScaler("cpu")
    try:
        with pytest.raises(NonFiniteLossError, match=r"step 3 .*--amp-dtype bfloat16"):
            scaled.fit()
    finally:
        scaled.close()
    monkeypatch.undo()

    # the run folder is protected, a resumed run must keep its settings ...
    with pytest.raises(ConfigError, match="already holds checkpoints"):
        Trainer(cfg, run)
    with pytest.raises(ConfigError, match=r"lr \(saved in step_\d+\.pt: lr=0\.0001; now: lr=0\.001,"):
        Trainer(replace(cfg, lr=1e-3), run, resume=True)
    # a damaged latest checkpoint says what a resume would take instead
    latest = run / "checkpoints" / "step_00000002.pt"
    good = latest.read_bytes()
    latest.write_bytes(good[: len(good) // 2])
    assert sorted(p.name for p in (run / "checkpoints").glob("step_*.pt")) == ["step_00000001.pt", "step_00000002.pt"]
    with pytest.raises(CheckpointError, match=r"step_00000002\.pt: .*; delete it to resume from step_00000001\.pt$"):
        Trainer(cfg, run, resume=True)
    latest.write_bytes(good)
    # ... and continues from the last checkpoint (a runtime field may change)
    result = train(replace(cfg, max_steps=3), run, resume=True)
    assert result.step == 3 and [m["step"] for m in read_metrics(run)] == [1, 2, 3]


def test_a_second_training_into_a_busy_run_folder_is_refused(toy_root, tmp_path):
    """E.g. a rerun while the workers of a killed torchrun still train there."""
    import subprocess
    import sys

    run = tmp_path / "run"
    first = Trainer(tiny(toy_root, max_steps=1), run)
    try:
        with pytest.raises(ConfigError, match=rf"{run} is being trained into by process {os.getpid()} on "):
            Trainer(tiny(toy_root, max_steps=1), run, resume=True)
        # a forked child (a DataLoader worker) does not keep the lock alive
        child = os.fork()
        if child == 0:
            os._exit(0 if first._lock.closed else 1)
        assert os.waitpid(child, 0)[1] == 0
    finally:
        first.close()
    # another process holding the lock (and it ends with that process)
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import fcntl, sys, time; f = open(sys.argv[1], 'a+'); fcntl.flock(f, fcntl.LOCK_EX); "
            "f.write('process 4242 on elsewhere'); f.flush(); print('locked', flush=True); time.sleep(60)",
            str(run / ".lock"),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(ConfigError, match="being trained into by process 4242 on elsewhere; wait for it"):
            Trainer(tiny(toy_root, max_steps=1), run, resume=True)
    finally:
        holder.kill()
        holder.wait()
    assert train(tiny(toy_root, max_steps=1), run, resume=True).step == 1  # free again


def test_a_file_system_without_locks_trains_unlocked(toy_root, tmp_path, monkeypatch, caplog):
    import errno
    import fcntl

    def no_locks(*args):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(fcntl, "flock", no_locks)
    with caplog.at_level("WARNING"):
        assert train(tiny(toy_root, max_steps=1), tmp_path / "run").step == 1
    assert "without the lock" in caplog.text


def test_trained_tiny_model_features_identify_vertices(tmp_path):
    """A few steps on coloured boxes: the feature at a vertex retrieves its own bank row."""
    root = write_toy_dataset(tmp_path / "toy", 8, num_subtypes=1, seed=1)
    cfg = tiny(
        root, feature_dim=32, decoder_channels=(64, 32), batch_size=8, lr=1e-3, bank_momentum=0.5, num_clutter=40
    )
    cfg = replace(cfg, max_steps=6, checkpoint_epochs=0)  # banks with little memory: a short run
    trainer = Trainer(cfg, tmp_path / "run")
    before = vertex_retrieval(trainer.extractor, trainer.bank, trainer.dataset, k=5)
    trainer.fit()
    after = vertex_retrieval(trainer.extractor, trainer.bank, trainer.dataset, k=5)
    trainer.close()
    assert before["num_vertices"] == after["num_vertices"] > 100
    assert before["topk"] < 2.5 * before["chance_topk"] < 0.3  # untrained: about chance (5 / 54)
    assert after["topk"] > 0.5 and after["topk"] > 5 * after["chance_topk"]
    assert after["top1"] > 2 * before["top1"]


def test_cli_trains_on_the_synthetic_benchmark(tmp_path):
    """``nemopose synth`` output (car crops 256 x 672, ~1000-vertex cuboids) -> two CPU steps."""
    from nemopose.data.synthetic.generate import SynthConfig, generate_synthetic

    data = tmp_path / "synth"
    generate_synthetic(data, SynthConfig(categories=("car",), n_train=2, n_test=0), workers=1, progress=False)
    run = tmp_path / "run"
    args = ["train", "--preset", "cpu-quick", "--data", str(data), "--category", "car", "--out", str(run)]
    args += ["--max-steps", "2", "--batch-size", "2", "--num-workers", "0", "--no-progress"]
    args += ["--feature-dim", "16", "--decoder-channels", "32,16"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert [m["step"] for m in read_metrics(run)] == [1, 2]
    model = load_for_inference(run / "checkpoints" / "step_00000002.pt")
    assert model.crop_size == (256, 672) and model.category == "car" and model.mesh_type == "multi_cuboid"
    assert len(model.meshes) == model.mesh_model.num_subtypes and min(m.num_vertices for m in model.meshes) > 500


def test_init_from_starts_the_backbone_from_another_run(toy_root, tmp_path):
    # a SingleCuboid run fine-tuned from a MultiCuboid run: same backbone weights at
    # step 0, fresh banks of the new mesh; a different backbone is refused by name
    source = tmp_path / "multi"
    train(tiny(toy_root, max_steps=2), source)
    trained = load_checkpoint(source)["extractor"]
    start = Trainer(tiny(toy_root, mesh_type="single_cuboid", init_from=str(source)), tmp_path / "single")
    for name, value in start.extractor.state_dict().items():
        assert torch.equal(value, trained[name]), name
    assert len(start.bank_args["num_vertices"]) == 1  # the single cuboid's bank, not the source's two
    fresh = Trainer(tiny(toy_root, mesh_type="single_cuboid"), tmp_path / "fresh")
    assert not all(torch.equal(v, trained[k]) for k, v in fresh.extractor.state_dict().items())
    with pytest.raises(ConfigError, match="decoder_channels"):
        Trainer(tiny(toy_root, decoder_channels=(16, 16), init_from=str(source)), tmp_path / "other")
    with pytest.raises(ConfigError, match="init-from"):
        Trainer(tiny(toy_root, init_from=str(tmp_path / "missing")), tmp_path / "none")


def test_progress_false_silences_every_bar(tmp_path, capfd):
    # fresh datasets, so that the vertex projection (with its own bar) is not cached yet
    for progress in (False, True):
        root = write_toy_dataset(tmp_path / f"toy-{progress}", 4, num_subtypes=1)
        capfd.readouterr()
        train(tiny(root, max_steps=1, progress=progress), tmp_path / f"run-{progress}")
        err = capfd.readouterr().err
        assert ("projecting" in err and "train" in err) if progress else err == ""


def test_an_unknown_split_or_category_is_refused_before_the_run_folder_is_made(toy_root, tmp_path):
    from nemopose.data import PreparedFormatError

    with pytest.raises(PreparedFormatError, match="has no split 'nope'"):
        train(tiny(toy_root, split="nope"), tmp_path / "a")
    with pytest.raises(PreparedFormatError, match="no category 'car'"):
        train(tiny(toy_root, category="car"), tmp_path / "b")
    assert not list(tmp_path.iterdir())
    # a failure after the lock (here: no images at all) leaves no folder holding only .lock
    from nemopose.data.format import records_path, write_records

    empty = shutil.copytree(toy_root, tmp_path / "empty-data")
    write_records(records_path(empty, "box", "train"), [])
    with pytest.raises(Exception, match="is empty"):
        train(tiny(empty), tmp_path / "c")
    assert not (tmp_path / "c").exists()
    # a folder that existed before is kept
    (tmp_path / "d").mkdir()
    with pytest.raises(Exception, match="is empty"):
        train(tiny(empty), tmp_path / "d")
    assert (tmp_path / "d").is_dir()


def test_a_dataset_handed_in_must_be_the_one_the_config_names(toy_root, tmp_path):
    from nemopose.data import PreparedDataset

    cfg = tiny(toy_root, max_steps=1)
    multi = PreparedDataset(toy_root, "box", "train", mesh_type="multi_cuboid")
    for field, value, needle in (
        ("mesh_type", "single_cuboid", "mesh_type 'multi_cuboid' but the config says 'single_cuboid'"),
        ("split", "test", "split 'train' but the config says 'test'"),
        ("data", str(tmp_path), "config.data is"),
        ("data", "", "config.data is"),
    ):
        with pytest.raises(ConfigError, match=needle):
            Trainer(replace(cfg, **{field: value}), tmp_path / field, dataset=multi)
        assert not (tmp_path / field).exists()  # refused before the run folder is made
    result = train(cfg, tmp_path / "ok", dataset=multi)  # the one it names: trains
    assert result.step == 1 and load_checkpoint(tmp_path / "ok")["step"] == 1


def test_a_feature_extractor_of_your_own_trains_resumes_and_loads(toy_root, tmp_path):
    from custom_extractor import TinyNet
    from nemopose.eval import estimate_poses
    from nemopose.pose import PoseConfig

    cfg = tiny(toy_root, extractor="custom_extractor:tiny", max_steps=2, checkpoint_every=1)
    train(cfg, tmp_path / "run")
    assert json.loads((tmp_path / "run" / "config.json").read_text())["extractor"] == "custom_extractor:tiny"
    assert train(replace(cfg, max_steps=3), tmp_path / "run", resume=True).step == 3  # rebuilt from the config
    # ... and from the run folder's config.json, as `nemopose train --resume` does, the extractor named again
    resume = ["train", "--out", str(tmp_path / "run"), "--resume", "--max-steps", "4"]
    result = CliRunner().invoke(main, [*resume, "--extractor", "custom_extractor:tiny"])
    assert result.exit_code == 0, result.output
    assert load_checkpoint(tmp_path / "run")["step"] == 4
    model = load_for_inference(tmp_path / "run", trust_extractor="custom_extractor:tiny")
    assert isinstance(model.extractor, TinyNet)
    assert isinstance(load_for_inference(tmp_path / "run", trust_extractor=True).extractor, TinyNet)
    (pose,) = estimate_poses(model, [np.zeros((64, 64, 3), np.uint8)], pose_config=PoseConfig(steps=2))
    assert np.isfinite(pose["azimuth"])
    for name, needle in (
        ("custom_extractor:unnormalized", "norms in .*expected unit vectors"),
        ("custom_extractor:stride_four", r"shape \(4, 16, 16, 16\).*expected \(4, 16, 8, 8\)"),
        ("custom_extractor:not_a_module", "returned int, not a torch.nn.Module"),
        ("custom_extractor:nothing", "has no 'nothing'"),
        ("os:getcwd", r"must take \(config, pretrained\); getcwd\(\) does not"),
        ("math:pi", "'pi' is not a function"),
        ("no_such_module:f", "cannot import no_such_module"),
        ("custom_extractor", "expected 'package.module:function'"),
    ):
        with pytest.raises(ConfigError, match=needle):
            train(replace(cfg, extractor=name), tmp_path / name.replace(":", "-"))
    assert train(replace(cfg, extractor="custom_extractor:zero_column", max_steps=1), tmp_path / "zeros").step == 1
    # fine-tuning between runs of one extractor: the unused backbone setting does not matter
    tuned = train(replace(cfg, backbone="resnet50", init_from=str(tmp_path / "run"), max_steps=1), tmp_path / "tuned")
    assert tuned.step == 1


_MODULE_THAT_RUNS_CODE = """
import pathlib
pathlib.Path(__file__).with_name("it_ran").write_text("the module was imported")
from custom_extractor import tiny as make
"""


def test_a_checkpoint_naming_a_module_is_not_imported_unless_named_again(toy_root, tmp_path, monkeypatch):
    """The attack of issue 28: a run folder or checkpoint from someone else naming a module
    that sits in the working directory (on PYTHONPATH=.) made loading it run that module."""
    import sys

    from PIL import Image
    from torch import nn

    from nemopose.engine.checkpoint import save_checkpoint

    run = tmp_path / "run"
    train(tiny(toy_root, extractor="custom_extractor:tiny", max_steps=1), run)
    state = {k: v for k, v in load_checkpoint(run).items() if k != "path"}
    state["config"]["extractor"] = "planted_r28:make"  # a checkpoint someone made, naming their module
    save_checkpoint(run / "checkpoints" / "step_00000001.pt", state)
    config = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps(dict(config, extractor="planted_r28:make")))
    (tmp_path / "planted_r28.py").write_text(_MODULE_THAT_RUNS_CODE)
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))  # as PYTHONPATH=. puts it there
    ran = tmp_path / "it_ran"
    with pytest.raises(CheckpointError, match=r"step_00000001.pt: field 'config.extractor' names .*'planted_r28:make'"):
        load_for_inference(run)
    with pytest.raises(CheckpointError, match="names the extractor 'planted_r28:make', not 'custom_extractor:tiny'"):
        load_for_inference(run, trust_extractor="custom_extractor:tiny")
    runner = CliRunner()
    photo = tmp_path / "photo.png"
    Image.fromarray(np.zeros((64, 64, 3), np.uint8)).save(photo)
    for args in (
        ["infer", "--checkpoint", str(run), str(photo), "--out", str(tmp_path / "poses"), "--device", "cpu"],
        ["evaluate", "--checkpoint", str(run), "--data", str(toy_root), "--splits", "train", "--out", "ev"],
        ["visualize", "--checkpoint", str(run), "--data", str(toy_root), "--split", "train", "--out", "fig"],
        ["train", "--out", str(run), "--resume", "--max-steps", "2"],
        ["train", "--out", str(tmp_path / "other"), "--config", str(run / "config.json")],
    ):
        result = runner.invoke(main, args)
        assert result.exit_code == 1 and "--extractor planted_r28:make" in result.output, (args, result.output)
        assert "Traceback" not in result.output
    assert not ran.exists() and "planted_r28" not in sys.modules  # never imported
    # named again, the user trusts it: it loads (and runs)
    assert isinstance(load_for_inference(run, trust_extractor="planted_r28:make").extractor, nn.Module)
    assert ran.read_text() == "the module was imported"


def test_crops_that_are_not_multiples_of_32_are_refused_naming_the_manifest_field(tmp_path):
    root = write_toy_dataset(tmp_path / "odd", 2, crop_size=(48, 64), num_subtypes=1)
    with pytest.raises(
        ConfigError, match=r"manifest.json: field 'categories.box.crop_size': \[48, 64\] is not a multiple of 32"
    ):
        train(tiny(root, max_steps=1), tmp_path / "run")


def test_a_resume_with_other_settings_names_both_values(toy_root, tmp_path):
    cfg = tiny(toy_root, max_steps=1)
    train(cfg, tmp_path / "run")
    with pytest.raises(
        ConfigError,
        match=r"cannot resume .*run with other settings: feature_dim \(saved in step_00000001.pt: "
        r"feature_dim=16; now: feature_dim=8, from the flags or the config file read",
    ):
        train(replace(cfg, feature_dim=8, max_steps=2), tmp_path / "run", resume=True)


def test_the_release_rules_sum_the_chunks_gradients_and_update_the_banks_after_each_chunk(
    toy_root, tmp_path, monkeypatch
):
    """accumulate="sum", bank_update="chunk" (the release's training): the optimiser gets the
    sum of each chunk's own loss gradient, each chunk's loss computed against the banks the
    chunks before it updated. Checked against the same computation written out by hand."""
    from nemopose.model import contrastive_loss

    cfg = tiny(toy_root, batch_size=4, accumulation_steps=2, accumulate="sum", bank_update="chunk", lr=1e-3)
    trainer = Trainer(cfg, tmp_path / "run")
    try:
        loader = iter(trainer.make_loader(0, 1))
        chunks = [next(loader) for _ in range(2)]
        model, bank = trainer.model, trainer.bank
        saved = (
            {k: v.clone() for k, v in model.state_dict().items()},
            {k: v.clone() for k, v in bank.state_dict().items()},
        )

        # by hand: chunk 1 against the banks as they are, update them, chunk 2 against the updated ones
        trainer._set_train_mode()
        grads = [torch.zeros_like(p) for p in model.parameters()]
        for batch in chunks:
            out = contrastive_loss(
                model(batch["image"]).float(),
                batch["vertices_2d"],
                batch["visible"],
                batch["mesh_index"],
                bank,
                trainer.loss_config,
                background_cells=batch["background_cells"],
            )
            model.zero_grad()
            (out.contrastive + cfg.clutter_reg_weight * out.clutter_reg).backward()  # the chunk's own mean
            grads = [g + p.grad for g, p in zip(grads, model.parameters())]
            bank.update_vertices(batch["mesh_index"], out.vertex_features, out.visible)
            bank.update_clutter(out.background_features)
        expected_bank = {k: v.clone() for k, v in bank.state_dict().items()}

        model.load_state_dict(saved[0])
        bank.load_state_dict(saved[1])
        seen = {}
        monkeypatch.setattr(
            trainer.optimizer, "step", lambda: seen.setdefault("grads", [p.grad.clone() for p in model.parameters()])
        )
        trainer.train_step(chunks, 0)
        for got, want in zip(seen["grads"], grads):
            torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-6)
        for name, value in bank.state_dict().items():
            torch.testing.assert_close(value, expected_bank[name], rtol=1e-5, atol=1e-6, msg=name)
    finally:
        trainer.close()


def test_the_release_preset_is_the_release_schedule():
    from nemopose.engine.config import PRESETS
    from nemopose.engine.schedule import learning_rate

    release = PRESETS["release"]
    assert (release.backbone, release.pretrained, release.epochs) == ("resnet50-release", "imagenet", 800)
    # an optimiser step every 10 batches of 108 images, their gradients summed, the banks updated every batch
    assert (release.batch_size, release.accumulation_steps, release.accumulate, release.bank_update) == (
        1080,
        10,
        "sum",
        "chunk",
    )
    assert (release.num_clutter, release.temperature, release.clutter_weight, release.remove_near_pix) == (
        2560,
        0.07,
        0.005,
        48.0,
    )
    assert (release.weight_decay, release.background_cells, release.vertex_mean) == (1e-4, "no_vertex", "batch")
    # lr 1e-4 in the first epoch, 1e-4 * 0.2 after, never compounded
    rates = [learning_rate(release, step, 3, 800 * 3) for step in (0, 2, 3, 5, 300, 2399)]
    assert rates == pytest.approx([1e-4, 1e-4, 2e-5, 2e-5, 2e-5, 2e-5])
