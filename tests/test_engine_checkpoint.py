"""Checkpoint files: atomic writes, latest/prune, clear errors for bad files."""

from dataclasses import replace

import pytest
import torch

import nemopose.engine.checkpoint as ckpt
from nemopose.engine.checkpoint import (
    CheckpointError,
    checkpoint_path,
    latest_checkpoint,
    list_checkpoints,
    load_checkpoint,
    load_for_inference,
    prune_checkpoints,
    save_checkpoint,
)
from nemopose.engine.config import PRESETS
from nemopose.engine.toydata import write_toy_dataset
from nemopose.engine.trainer import train


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A toy dataset (with a test split) and a NeMo run trained for one step on it."""
    from pose_oracle import add_test_splits

    tmp = tmp_path_factory.mktemp("tiny")
    root = add_test_splits(write_toy_dataset(tmp / "toy", 4, num_subtypes=2), levels=(("test", 0),))
    config = replace(
        PRESETS["cpu-quick"], data=str(root), category="box", max_steps=1, batch_size=2, num_workers=0,
        feature_dim=8, decoder_channels=(16, 8), num_clutter=16, progress=False,
    )  # fmt: skip
    train(config, tmp / "run")
    return root, tmp / "run"


def _state(run) -> dict:
    """A run's latest checkpoint state, to edit and save elsewhere."""
    return {k: v for k, v in load_checkpoint(run).items() if k != "path"}


def test_a_checkpoint_category_that_leads_out_of_the_folder_is_refused(tiny_run, tmp_path):
    """The attack of issue 28: a checkpoint of category "../../x" made evaluate write
    ``<out>/predictions/../../x``, outside --out."""
    from nemopose.engine.config import ConfigError
    from nemopose.eval import evaluate

    root, run = tiny_run
    state = _state(run)
    out = tmp_path / "a" / "out"
    crafted = save_checkpoint(tmp_path / "category.pt", dict(state, category="../../escaped"))
    with pytest.raises(CheckpointError, match=r"category.pt: field 'category': '../../escaped' is not a category"):
        evaluate(crafted, root, out, splits=("test",), num_workers=0, device="cpu", progress=False)
    config = save_checkpoint(tmp_path / "config.pt", dict(state, config=dict(state["config"], category="../x")))
    with pytest.raises(ConfigError, match=r"config.pt \(field 'config'\): TrainConfig.category .*'../x' is not"):
        load_for_inference(config)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["category.pt", "config.pt"]  # nothing written


def test_save_is_atomic_and_a_failed_write_keeps_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "checkpoints" / "step_00000001.pt"
    save_checkpoint(path, {"a": torch.arange(3)})
    assert torch.equal(torch.load(path)["a"], torch.arange(3))

    def broken_save(obj, f):
        f.write(b"half a checkpoint")
        raise OSError("disk full")

    monkeypatch.setattr(ckpt.torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(path, {"a": torch.arange(5)})
    monkeypatch.undo()
    assert torch.equal(torch.load(path)["a"], torch.arange(3))
    assert sorted(p.name for p in path.parent.iterdir()) == ["step_00000001.pt"]  # no temporary file left


def test_ctrl_c_while_writing_is_a_keyboard_interrupt_and_leaves_no_file(tmp_path, monkeypatch):
    """torch's zip writer raises its own error when closing a file cut short by Ctrl-C;
    what comes out is the interrupt, not something that reads like corruption."""
    path = tmp_path / "checkpoints" / "step_00000001.pt"

    def interrupted_save(obj, f):
        try:
            f.write(b"half")
            raise KeyboardInterrupt
        finally:
            raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 121022016 vs 121021904")

    monkeypatch.setattr(ckpt.torch, "save", interrupted_save)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(path, {"a": torch.arange(3)})
    assert list(path.parent.iterdir()) == []


def test_partial_checkpoint_writes_are_removed_and_nothing_else(tmp_path):
    from nemopose.engine.checkpoint import remove_partial_checkpoints

    assert remove_partial_checkpoints(tmp_path) == []
    save_checkpoint(checkpoint_path(tmp_path, 3), {"step": 3})
    folder = tmp_path / "checkpoints"
    for name in (
        ".step_00000004.pt.x1y2.tmp",
        ".step_00000005.pt.abc.tmp",
        ".notes.txt.abc.tmp",
        "step_00000006.pt.tmp",
    ):
        (folder / name).write_bytes(b"torn")
    removed = remove_partial_checkpoints(tmp_path)
    assert [p.name for p in removed] == [".step_00000004.pt.x1y2.tmp", ".step_00000005.pt.abc.tmp"]
    assert sorted(p.name for p in folder.iterdir()) == [
        ".notes.txt.abc.tmp",
        "step_00000003.pt",
        "step_00000006.pt.tmp",
    ]


def test_latest_ignores_temporary_and_foreign_files_and_prune_keeps_the_newest(tmp_path):
    assert latest_checkpoint(tmp_path) is None
    for step in (2, 10, 7):
        save_checkpoint(checkpoint_path(tmp_path, step), {"step": step})
    (tmp_path / "checkpoints" / ".step_00000099.pt.abc.tmp").write_bytes(b"torn")
    (tmp_path / "checkpoints" / "notes.txt").write_text("x")
    assert [p.name for p in list_checkpoints(tmp_path)] == ["step_00000002.pt", "step_00000007.pt", "step_00000010.pt"]
    assert latest_checkpoint(tmp_path).name == "step_00000010.pt"
    removed = prune_checkpoints(tmp_path, keep=2)
    assert [p.name for p in removed] == ["step_00000002.pt"]
    assert [p.name for p in list_checkpoints(tmp_path)] == ["step_00000007.pt", "step_00000010.pt"]


def test_bad_checkpoints_raise_errors_naming_the_file(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.pt")
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_for_inference(tmp_path)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"this is not a checkpoint")
    with pytest.raises(CheckpointError, match="garbage.pt"):
        load_checkpoint(garbage)
    foreign = tmp_path / "foreign.pt"
    torch.save({"model": torch.zeros(2)}, foreign)
    with pytest.raises(CheckpointError, match=r"foreign\.pt.*not a nemopose checkpoint"):
        load_for_inference(foreign)
    # each loader names the command that reads the other kind
    from nemopose.baseline.checkpoint import BASELINE_CHECKPOINT_FORMAT, load_baseline_checkpoint

    baseline = tmp_path / "baseline.pt"
    torch.save({"format": BASELINE_CHECKPOINT_FORMAT, "version": 1}, baseline)
    with pytest.raises(
        CheckpointError,
        match=r"baseline\.pt: not a nemopose checkpoint .*it is a baseline checkpoint, which the nemopose baseline "
        r"commands read",
    ):
        load_checkpoint(baseline)
    nemo = tmp_path / "nemo.pt"
    torch.save({"format": ckpt.CHECKPOINT_FORMAT, "version": ckpt.CHECKPOINT_VERSION}, nemo)
    with pytest.raises(
        CheckpointError,
        match=r"nemo\.pt: not a nemopose baseline checkpoint .*it is a NeMo checkpoint, which nemopose evaluate",
    ):
        load_baseline_checkpoint(nemo)
    with pytest.raises(
        CheckpointError, match=r"foreign\.pt: not a nemopose baseline checkpoint \(field 'format'[^(]*$"
    ):
        load_baseline_checkpoint(foreign)
    partial = tmp_path / "partial.pt"
    torch.save({"format": ckpt.CHECKPOINT_FORMAT, "version": ckpt.CHECKPOINT_VERSION, "config": {}}, partial)
    with pytest.raises(CheckpointError, match=r"partial\.pt.*lacks field 'category'"):
        load_checkpoint(partial)
    # code in a pickle is refused (weights-only loading)
    evil = tmp_path / "evil.pt"
    torch.save({"format": ckpt.CHECKPOINT_FORMAT, "obj": pytest.raises}, evil)
    with pytest.raises(CheckpointError, match="evil.pt"):
        load_checkpoint(evil)


def test_non_checkpoint_files_get_a_short_message_and_the_camera_field_is_checked(tmp_path):
    notes = tmp_path / "config.json"
    notes.write_text('{"lr": 0.001}')
    with pytest.raises(CheckpointError, match=r"config\.json: not a checkpoint file") as info:
        load_checkpoint(notes)
    assert "weights_only" not in str(info.value)  # torch's advice does not apply to a foreign file

    root = write_toy_dataset(tmp_path / "toy", 4, crop_size=(64, 64), num_subtypes=1, target_vertices=60, seed=0)
    config = replace(
        PRESETS["cpu-quick"],
        data=str(root),
        category="box",
        mesh_type="single_cuboid",
        max_steps=1,
        batch_size=2,
        num_workers=0,
        feature_dim=8,
        decoder_channels=(16, 8),
        num_clutter=16,
        progress=False,
    )
    run = tmp_path / "run"
    train(config, run)
    state = load_checkpoint(run)
    assert load_for_inference(run).camera == (pytest.approx(1.0), pytest.approx(state["camera"]["viewport"]))
    cases = [({"focal": 1.0}, "malformed field 'camera'"), ({"focal": 1.0, "viewport": -3.0}, "positive")]
    cases += [
        ({"focal": 1.0, "viewport": 3.0, "object_size": bad}, "'camera.object_size' must be a positive number")
        for bad in (0.0, "9", float("nan"))
    ]
    for bad, expect in cases:
        path = tmp_path / "bad" / "step_00000001.pt"
        save_checkpoint(path, {**{k: v for k, v in state.items() if k != "path"}, "camera": bad})
        with pytest.raises(CheckpointError, match=expect):
            load_for_inference(path)
    # the camera is part of every checkpoint, with its object size; None where the training data had no records
    no_camera = tmp_path / "no_camera" / "step_00000001.pt"
    save_checkpoint(no_camera, {k: v for k, v in state.items() if k not in ("path", "camera")})
    with pytest.raises(CheckpointError, match="checkpoint lacks field 'camera'"):
        load_for_inference(no_camera)
    no_size = tmp_path / "no_size" / "step_00000001.pt"
    save_checkpoint(
        no_size, {**{k: v for k, v in state.items() if k != "path"}, "camera": {"focal": 1.0, "viewport": 3.0}}
    )
    with pytest.raises(CheckpointError, match=r"'camera.object_size' must be a positive number; got None"):
        load_for_inference(no_size)
    unmeasured = tmp_path / "unmeasured" / "step_00000001.pt"
    save_checkpoint(unmeasured, {**{k: v for k, v in state.items() if k != "path"}, "camera": None})
    assert (load_for_inference(unmeasured).camera, load_for_inference(unmeasured).object_size) == (None, None)
    assert load_for_inference(run).object_size == pytest.approx(state["camera"]["object_size"])


def test_a_full_disk_while_writing_a_checkpoint_names_the_file(tmp_path, monkeypatch):
    import errno
    import shutil
    from collections import namedtuple

    def save_on_a_full_disk(state, f):
        f.write(b"PK" * 100)
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 68712832 vs 68712724")

    monkeypatch.setattr(torch, "save", save_on_a_full_disk)
    monkeypatch.setattr(shutil, "disk_usage", lambda path: namedtuple("usage", "total used free")(10, 10, 0))
    path = tmp_path / "checkpoints" / "step_00000003.pt"
    with pytest.raises(OSError, match=r"cannot write the checkpoint .*step_00000003.pt: no space left") as info:
        save_checkpoint(path, {"step": 3})
    assert info.value.errno == errno.ENOSPC
    assert not path.exists() and list(path.parent.iterdir()) == []  # the temporary file is removed
    # with space left, torch's own error stands
    monkeypatch.setattr(shutil, "disk_usage", lambda path: namedtuple("usage", "total used free")(10**12, 0, 10**12))
    with pytest.raises(RuntimeError, match="unexpected pos"):
        save_checkpoint(path, {"step": 3})


def _flip_bytes_of_the_largest_tensor(path) -> None:
    """Corrupt a torch.save archive as a bad disk or copy does: flip bytes inside the data
    of its largest tensor storage (stored raw, ``<name>/data/<key>``), the zip left valid."""
    import struct
    import zipfile

    with zipfile.ZipFile(path) as archive:
        info = max((i for i in archive.infolist() if "/data/" in i.filename), key=lambda i: i.file_size)
    data = bytearray(path.read_bytes())
    name_len, extra_len = struct.unpack("<HH", data[info.header_offset + 26 : info.header_offset + 30])
    start = info.header_offset + 30 + name_len + extra_len
    for k in range(8):
        data[start + info.file_size // 2 + k] ^= 0x5A
    path.write_bytes(bytes(data))


def test_flipped_bytes_inside_a_saved_tensor_are_refused_naming_the_tensor(tiny_run, tmp_path):
    """The attack of issue 28: bytes changed inside a weight tensor loaded silently and
    evaluate wrote predictions from it (a torch archive has no checksum torch checks)."""
    from click.testing import CliRunner

    from nemopose.cli import main

    root, run = tiny_run
    state = _state(run)
    assert set(state["tensor_sha256"]) == set(ckpt.tensor_digests(state))  # every tensor has its checksum
    path = save_checkpoint(tmp_path / "run" / "checkpoints" / "step_00000001.pt", state)
    _flip_bytes_of_the_largest_tensor(path)
    flipped = torch.load(path, weights_only=True)  # what torch itself makes of it: no complaint
    changed = [
        name
        for (name, before), (_, after) in zip(ckpt._tensors(state), ckpt._tensors(flipped))
        if not torch.equal(before.view(-1).view(torch.uint8), after.view(-1).view(torch.uint8))
    ]
    assert changed  # the flip landed in a tensor
    with pytest.raises(CheckpointError, match=rf"step_00000001.pt: tensor '{changed[0]}' differs from the checksum"):
        load_checkpoint(path)
    args = ["evaluate", "--checkpoint", str(tmp_path / "run"), "--data", str(root), "--splits", "test"]
    result = CliRunner().invoke(main, [*args, "--out", str(tmp_path / "out"), "--device", "cpu", "--no-progress"])
    assert result.exit_code == 1 and f"tensor '{changed[0]}' differs from the checksum" in result.output
    assert not (tmp_path / "out").exists()
    # a checksum that is missing, or a tensor that is, is refused too; a file without any checksums (written by
    # an older nemopose) loads, with a warning
    for edited, message in (
        ({**state, "extra": torch.ones(2)}, "tensor 'extra' has no checksum"),
        ({k: v for k, v in state.items() if k != "clutter_by_subtype"} | {"banks": {}}, "is missing from it"),
    ):
        torch.save(edited, tmp_path / "edited.pt")
        with pytest.raises(CheckpointError, match=message):
            load_checkpoint(tmp_path / "edited.pt")
    torch.save({k: v for k, v in state.items() if k != "tensor_sha256"}, tmp_path / "old.pt")
    assert load_for_inference(tmp_path / "old.pt").category == "box"


def test_non_finite_or_non_unit_weights_and_banks_are_refused_naming_the_tensor(tiny_run, tmp_path):
    """NaN feature banks gave exit 0 and NaN losses; such a model is refused when loaded."""
    state = _state(run := tiny_run[1])
    banks, extractor = state["banks"], state["extractor"]
    weight = next(k for k, v in extractor.items() if v.is_floating_point() and v.dim() == 4)
    nan_vertex, scaled_vertex = banks["vertex_features"].clone(), banks["vertex_features"].clone()
    nan_vertex[1, 2, 0] = float("nan")
    scaled_vertex[1, 3] *= 2.0
    scaled_clutter = banks["clutter_features"].clone()
    scaled_clutter[5] *= 0.5
    broken_weight = extractor[weight].clone()
    broken_weight.view(-1)[7] = float("inf")
    for edit, message in (
        ({"banks": {**banks, "vertex_features": nan_vertex}}, "'banks.vertex_features' holds 1 non-finite"),
        ({"banks": {**banks, "vertex_features": scaled_vertex}}, r"'banks.vertex_features\[1\]' row 3 has norm 2"),
        ({"banks": {**banks, "clutter_features": scaled_clutter}}, "'banks.clutter_features' row 5 has norm 0.5"),
        ({"banks": {**banks, "clutter_features": torch.zeros_like(scaled_clutter)}}, ".* row 0 has norm 0"),
        ({"extractor": {**extractor, weight: broken_weight}}, f"'extractor.{weight}' holds 1 non-finite"),
    ):
        path = save_checkpoint(tmp_path / "bad.pt", {**state, **edit})  # written with valid checksums
        with pytest.raises(CheckpointError, match=rf"bad.pt: tensor {message}"):
            load_for_inference(path)
    zero_row = banks["clutter_features"].clone()
    zero_row[2] = 0.0  # the zero feature an extractor may give at a masked cell: allowed
    assert load_for_inference(
        save_checkpoint(tmp_path / "ok.pt", {**state, "banks": {**banks, "clutter_features": zero_row}})
    )
    assert load_for_inference(run).category == "box"


def test_a_zip_that_is_not_a_torch_archive_gets_a_nemopose_message(tmp_path):
    import zipfile

    with zipfile.ZipFile(tmp_path / "notes.pt", "w") as archive:
        archive.writestr("readme.txt", "hello")
    with pytest.raises(
        CheckpointError, match=r"notes.pt: not a checkpoint file: a zip archive, but not one torch.save"
    ) as info:
        load_checkpoint(tmp_path / "notes.pt")
    assert "readme.txt" in str(info.value) and "inline_container" not in str(info.value)
