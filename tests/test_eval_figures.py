"""Figure panels, ``visualize`` and ``infer`` (the latter two on the oracle model)."""

import json
import math
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from PIL import Image

from nemopose.cli import main
from nemopose.data.format import read_records
from nemopose.engine.toydata import write_toy_dataset
from nemopose.eval import EvalError, build_solver, estimate_poses, infer, letterbox, visualize
from nemopose.eval.figures import OCCLUDER_COLOURS, loss_landscapes, mesh_overlay, occluder_image
from nemopose.geometry import PascalCamera
from nemopose.mesh import cuboid_mesh
from nemopose.pose import PoseConfig
from nemopose.render import rasterize_mesh
from pose_oracle import add_test_splits, oracle_model


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return write_toy_dataset(
        tmp_path_factory.mktemp("toy"), 3, crop_size=(128, 128), num_subtypes=1, target_vertices=120, seed=3
    )


def test_occluder_image_colours_and_upsampling():
    silhouette = np.array([[0, 1], [1, 1]], dtype=bool)
    occluder = np.array([[1, 0], [0, 1]], dtype=bool)  # (0, 0) is outside the mesh: background
    rgb = occluder_image(silhouette, occluder)
    assert tuple(rgb[0, 0]) == OCCLUDER_COLOURS["background"]
    assert tuple(rgb[0, 1]) == tuple(rgb[1, 0]) == OCCLUDER_COLOURS["visible"]
    assert tuple(rgb[1, 1]) == OCCLUDER_COLOURS["occluded"]
    big = occluder_image(silhouette, occluder, (16, 16))  # each cell becomes 8 x 8 pixels
    assert big.shape == (16, 16, 3)
    assert (big[8:, 8:] == np.asarray(OCCLUDER_COLOURS["occluded"])).all()
    assert (big[:8, :8] == np.asarray(OCCLUDER_COLOURS["background"])).all()


def test_mesh_overlay_tints_exactly_the_silhouette():
    mesh = cuboid_mesh(torch.tensor([-0.3, -0.5, -0.2]), torch.tensor([0.3, 0.5, 0.2]), target_vertices=100)
    camera = PascalCamera(
        torch.tensor([0.6]),
        torch.tensor([0.3]),
        torch.tensor([0.1]),
        torch.tensor([5.0]),
        torch.tensor([[48.0, 32.0]]),
        1.0,
        150.0,
    )
    image = np.full((64, 96, 3), 0.5)
    out = mesh_overlay(image, mesh, camera)
    mask = rasterize_mesh(mesh.vertices.double(), mesh.faces, camera.to(torch.float64), (64, 96)).mask[0].numpy()
    assert mask.sum() > 100
    changed = (np.abs(out - image) > 1e-9).any(-1)
    assert np.array_equal(changed, mask)
    assert out.min() >= 0 and out.max() <= 1


def test_photo_overlay_draws_each_object_where_its_camera_puts_it_on_the_shrunk_photo():
    from nemopose.eval.figures import OBJECT_COLOURS, photo_overlay

    mesh = cuboid_mesh(torch.tensor([-0.3, -0.5, -0.2]), torch.tensor([0.3, 0.5, 0.2]), target_vertices=100)
    at = lambda x, y: PascalCamera(
        torch.tensor([0.6]),
        torch.tensor([0.3]),
        torch.tensor([0.1]),
        torch.tensor([5.0]),
        torch.tensor([[x, y]]),
        1.0,
        3000.0,
    )
    photo = np.zeros((1500, 2000, 3), dtype=np.uint8)  # black: whatever is drawn shows
    boxes = [[500.0, 300.0, 1100.0, 900.0], [1300.0, 800.0, 1900.0, 1400.0]]
    out = photo_overlay(
        photo, [(mesh, at(800.0, 600.0), boxes[0]), (mesh, at(1600.0, 1100.0), boxes[1])], max_side=1280
    )
    assert out.shape == (960, 1280, 3)  # the longer side shrunk to 1280
    drawn = (out > 0).any(-1)
    for camera, colour in (
        (at(800.0 * 0.64, 600.0 * 0.64), OBJECT_COLOURS[0]),
        (at(1600.0 * 0.64, 1100.0 * 0.64), OBJECT_COLOURS[1]),
    ):
        shrunk = PascalCamera(
            camera.azimuth, camera.elevation, camera.theta, camera.distance, camera.principal, 1.0, 3000.0 * 0.64
        )
        mask = rasterize_mesh(mesh.vertices.double(), mesh.faces, shrunk.to(torch.float64), (960, 1280)).mask[0].numpy()
        assert mask.sum() > 1000 and drawn[mask].all()
        tinted = out[mask]
        assert np.allclose(tinted / tinted.max(axis=1, keepdims=True), np.array(colour) / max(colour), atol=0.02)
    # the boxes' outlines in the objects' colours, at the shrunk coordinates
    assert np.allclose(out[192, 320:704], OBJECT_COLOURS[0]) and np.allclose(out[512:896, 1216], OBJECT_COLOURS[1])


def test_figures_and_errors_take_a_pose_on_any_device(device):
    from nemopose.eval.metrics import pose_errors

    mesh = cuboid_mesh(torch.tensor([-0.3, -0.5, -0.2]), torch.tensor([0.3, 0.5, 0.2]), target_vertices=100)
    camera = PascalCamera(
        torch.tensor([0.6]),
        torch.tensor([0.3]),
        torch.tensor([0.1]),
        torch.tensor([5.0]),
        torch.tensor([[48.0, 32.0]]),
        1.0,
        150.0,
    )
    image = np.full((64, 96, 3), 0.5)
    assert np.array_equal(mesh_overlay(image, mesh, camera.to(device)), mesh_overlay(image, mesh, camera))
    pred = [torch.tensor([0.1, 0.2], device=device)] * 3
    gt = [torch.tensor([0.1, 0.7])] * 3
    errors = pose_errors(pred, gt)
    assert errors.device.type == "cpu" and errors[0] == pytest.approx(0.0, abs=1e-7) and errors[1] > 0.4


def test_loss_landscape_is_lowest_at_the_ground_truth(toy):
    model = oracle_model(toy)
    record = read_records(toy / "box" / "train" / "records.jsonl")[0]
    solver = build_solver(model, PoseConfig(), "cpu")
    from nemopose.data import PreparedDataset

    sample = PreparedDataset(toy, "box", "train", mesh_type=None)[0]
    features = model.extractor(sample["image"][None])[0]
    f64 = lambda v: torch.tensor([v], dtype=torch.float64)  # noqa: E731
    camera = PascalCamera(
        f64(record.azimuth),
        f64(record.elevation),
        f64(record.theta),
        f64(record.distance),
        torch.tensor([record.principal], dtype=torch.float64),
        f64(record.focal),
        f64(record.viewport),
    )
    scapes = loss_landscapes(solver, features, camera, 0, step_deg=10.0)
    assert set(scapes) == {"azimuth", "elevation", "theta"}
    for name, (offsets, losses) in scapes.items():
        assert offsets[0] == -offsets[-1] and 0.0 in offsets
        assert abs(offsets[np.argmin(losses)]) <= 10.0, name


def test_visualize_writes_the_four_panels(toy, tmp_path):
    model = oracle_model(toy)
    ids = [r.id for r in read_records(toy / "box" / "train" / "records.jsonl")][1:3]
    paths = visualize(
        model, toy, "train", tmp_path, ids=ids, pose_config=PoseConfig(steps=30), step_deg=15.0, device="cpu"
    )
    names = sorted(p.name for p in paths)
    assert names == sorted(f"train-{i}{s}.png" for i in ids for s in ("", "_input", "_mesh", "_occluder"))
    for p in paths:
        with Image.open(p) as im:
            assert im.format == "PNG" and im.size[0] > 50
    with Image.open(tmp_path / f"train-{ids[0]}_occluder.png") as im:
        assert im.size == (128, 128)
    # the same image of another split (test and test_L1 share their ids) does not overwrite them
    add_test_splits(toy)
    shared = read_records(toy / "box" / "test" / "records.jsonl")[0].id
    first = visualize(
        model, toy, "test", tmp_path, ids=[shared], pose_config=PoseConfig(steps=3), landscape=False, device="cpu"
    )
    second = visualize(
        model, toy, "test_L1", tmp_path, ids=[shared], pose_config=PoseConfig(steps=3), landscape=False, device="cpu"
    )
    assert not set(first) & set(second) and all(p.is_file() for p in first + second)
    with pytest.raises(EvalError, match="no record with id 'nope'"):
        visualize(model, toy, "train", tmp_path, ids=["nope"], device="cpu")


def test_infer_and_visualize_refuse_a_folder_another_process_writes(toy, tmp_path):
    from lock_holder import hold_in_another_process, stop

    model = oracle_model(toy)
    holder = hold_in_another_process(tmp_path / "busy")
    try:
        for run in (
            lambda: infer(model, toy / "box" / "train" / "images", tmp_path / "busy", device="cpu"),
            lambda: visualize(model, toy, "train", tmp_path / "busy", count=1, landscape=False, device="cpu"),
        ):
            with pytest.raises(EvalError, match=rf"busy is being written by process {holder.pid} on .*a test holder"):
                run()
        assert sorted(p.name for p in (tmp_path / "busy").iterdir()) == [".lock"]  # nothing written
    finally:
        stop(holder)


def test_visualize_command_draws_a_whole_short_split_and_says_so(tmp_path, caplog):
    from nemopose.engine.config import TrainConfig
    from nemopose.engine.trainer import train

    root = write_toy_dataset(tmp_path / "toy", num_images=3)
    cfg = TrainConfig(
        data=str(root),
        category="box",
        backbone="resnet18",
        pretrained="none",
        feature_dim=16,
        decoder_channels=(32, 16),
        batch_size=3,
        epochs=1,
        max_steps=1,
        num_workers=0,
        num_clutter=32,
        device="cpu",
        progress=False,
        checkpoint_every=0,
    )
    train(cfg, tmp_path / "run")
    args = [
        "visualize",
        "--checkpoint",
        str(tmp_path / "run"),
        "--data",
        str(root),
        "--split",
        "train",
        "--count",
        "7",
        "--out",
        str(tmp_path / "v"),
        "--no-landscape",
        "--steps",
        "2",
        "--no-progress",
        "--device",
        "cpu",
    ]
    caplog.set_level("INFO", logger="nemopose")
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert "holds 3 images; drawing all of them" in caplog.text
    assert len(list((tmp_path / "v").glob("train-*_input.png"))) == 3


def test_letterbox_keeps_the_aspect_and_centres():
    image = np.zeros((50, 100, 3), dtype=np.uint8)
    image[:, :50] = 255
    crop, scale, (x0, y0) = letterbox(image, (64, 64))
    assert scale == pytest.approx(0.64) and (x0, y0) == (0, 16)
    assert crop[:16].max() == 0 and crop[48:].max() == 0  # padding above and below
    assert crop[30, 10].min() == pytest.approx(1.0) and crop[30, 50].max() == 0.0


def test_infer_finds_the_poses_of_plain_images(toy, tmp_path):
    model = oracle_model(toy)
    records = read_records(toy / "box" / "train" / "records.jsonl")
    rows = infer(
        model,
        toy / "box" / "train" / "images",
        tmp_path,
        pose_config=PoseConfig(translation=True, steps=150),
        viewport=records[0].viewport,
        device="cpu",
    )
    assert [r["file"].split("/")[-1] for r in rows] == [f"{r.id}.png" for r in records]
    from nemopose.eval.metrics import pose_errors

    for row, record in zip(rows, records):
        err = pose_errors(
            ([row["azimuth"]], [row["elevation"]], [row["theta"]]),
            ([record.azimuth], [record.elevation], [record.theta]),
        )
        # a 16 x 16 feature map of an object about 10 cells wide, its centre unknown:
        # a few degrees (with the centre given, as in evaluate, it is below 3)
        assert math.degrees(err.item()) < 8.0
        # the object centre found in the original image is the annotated principal point
        assert np.allclose(row["centre"], record.principal, atol=4.0)
        assert (tmp_path / f"{record.id}_overlay.png").is_file()
    lines = (tmp_path / "poses.jsonl").read_text().splitlines()
    assert [json.loads(line)["file"] for line in lines] == [r["file"] for r in rows]


def test_estimate_poses_of_in_memory_images_equals_infer_on_their_files(toy, tmp_path):
    records = read_records(toy / "box" / "train" / "records.jsonl")
    files = sorted((toy / "box" / "train" / "images").iterdir())
    config = PoseConfig(translation=True, steps=20)
    model = oracle_model(toy)
    on_files = infer(
        model, files, tmp_path, pose_config=config, viewport=records[0].viewport, device="cpu", overlays=False
    )
    pil = [Image.open(f) for f in files]
    arrays = [np.asarray(im.convert("RGBA")) for im in pil]  # (H, W, 4): the alpha is dropped
    for images in (pil, arrays):
        rows = estimate_poses(
            model, images, pose_config=config, viewport=records[0].viewport, batch_size=2, device="cpu"
        )
        assert rows == [
            dict(image=n, **{k: v for k, v in r.items() if k not in ("file", "overlay", "photo_overlay")})
            for n, r in enumerate(on_files)
        ]
    grey = np.asarray(pil[0].convert("L"))
    from nemopose.eval.inference import _as_rgb

    assert np.array_equal(_as_rgb(grey, 0), np.repeat(grey[:, :, None], 3, axis=2))  # (H, W): grey
    for bad, needle in (
        (grey.astype(np.float32), "images\\[1\\]: .*shape \\(128, 128\\) and dtype float32"),
        ("a.png", "images\\[1\\]: .*got str"),
    ):
        with pytest.raises(EvalError, match=needle):
            estimate_poses(model, [grey, bad], device="cpu")


def test_cli_infer_rejects_files_that_are_not_images(tmp_path):
    bad = tmp_path / "broken.png"
    bad.write_text("not a png")
    ckpt = tmp_path / "fake.pt"
    ckpt.write_text("x")
    result = CliRunner().invoke(
        main, ["infer", "--checkpoint", str(ckpt), str(bad), "--out", str(tmp_path / "o"), "--device", "cpu"]
    )
    assert result.exit_code != 0 and "fake.pt" in result.output and "Traceback" not in result.output


class _AnyImageExtractor(torch.nn.Module):
    """Unit features of any image (a fixed random 1x1 convolution over 8 x 8 cells), for
    photos the oracle has no table entry for."""

    def __init__(self):
        super().__init__()
        self.conv = torch.nn.Conv2d(3, 16, 1)
        torch.nn.init.normal_(self.conv.weight, generator=torch.Generator().manual_seed(0))

    def forward(self, images):
        return torch.nn.functional.normalize(self.conv(torch.nn.functional.avg_pool2d(images, 8)) + 1e-3, dim=1)


def test_infer_reports_centres_inside_even_very_elongated_photos(toy, tmp_path):
    """Issue 28: a 4000 x 10 photo, letterboxed 0.3 pixels tall, had its object centre
    reported hundreds of pixels outside it: the offset was rounded to whole pixels and the
    object was found in the crop's zero padding."""
    model = replace(oracle_model(toy), extractor=_AnyImageExtractor())
    rng = np.random.default_rng(0)
    for w, h in ((4000, 10), (10, 4000), (333, 77)):
        path = tmp_path / f"photo_{w}x{h}.png"
        Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)).save(path)
        (row,) = infer(
            model, [path], tmp_path / f"out_{w}x{h}", pose_config=PoseConfig(translation=True, steps=20), device="cpu"
        )
        assert 0 <= row["centre"][0] <= w and 0 <= row["centre"][1] <= h, (w, h, row["centre"])
        # the crop's centre maps back to the photo's centre exactly, whatever the aspect
        (still,) = estimate_poses(model, [np.asarray(Image.open(path))], pose_config=PoseConfig(steps=2))
        assert still["centre"] == pytest.approx([w / 2, h / 2], abs=1e-6) or still["principal"] != [64.0, 64.0]
        fixed = estimate_poses(
            model, [np.asarray(Image.open(path))], pose_config=PoseConfig(steps=2, translation=False)
        )
        assert fixed[0]["centre"] == pytest.approx([w / 2, h / 2], abs=1e-6)


class _BlackLooksLikeTheObject(torch.nn.Module):
    """Features that make black crop cells (the zero padding beyond a photo) the object's:
    the mean of its vertex rows there, the clutter direction elsewhere."""

    def __init__(self, model):
        super().__init__()
        self.object = torch.nn.functional.normalize(model.mesh_model.vertex_bank(0).mean(0), dim=0)
        self.clutter = torch.nn.functional.normalize(model.mesh_model.clutter_features.mean(0), dim=0)

    def forward(self, images):
        black = torch.nn.functional.avg_pool2d(images, 8).sum(1, keepdim=True) < 1e-6  # (B, 1, h, w)
        return torch.where(black, self.object[None, :, None, None], self.clutter[None, :, None, None])


def test_no_object_is_found_in_the_zero_padding_beyond_a_photo(toy, tmp_path):
    model = oracle_model(toy)
    model = replace(model, extractor=_BlackLooksLikeTheObject(model))
    photo = np.full((100, 100, 3), 128, dtype=np.uint8)
    box = [0, 40, 20, 60]  # at the photo's left edge: its crop reaches beyond it, where the features call the object
    (row,) = estimate_poses(
        model, [photo], boxes=[box], object_size=60, pose_config=PoseConfig(translation=True, steps=20)
    )
    assert 0 <= row["centre"][0] <= 100 and 0 <= row["centre"][1] <= 100, row["centre"]


def test_infer_assumes_the_training_camera_stored_with_the_model(toy, tmp_path):
    from dataclasses import replace

    records = read_records(toy / "box" / "train" / "records.jsonl")
    images = toy / "box" / "train" / "images"
    config = PoseConfig(translation=True, steps=20)
    given = infer(
        oracle_model(toy), images, tmp_path / "a", pose_config=config, viewport=records[0].viewport, device="cpu"
    )
    model = replace(oracle_model(toy), camera=(1.0, records[0].viewport))
    stored = infer(model, images, tmp_path / "b", pose_config=config, device="cpu", overlays=False)
    assert [r["viewport"] for r in stored] == [records[0].viewport] * len(records)
    for a, b in zip(given, stored):
        assert (a["azimuth"], a["elevation"], a["theta"], a["loss"]) == (
            b["azimuth"],
            b["elevation"],
            b["theta"],
            b["loss"],
        )
    # a model that does not say falls back to PASCAL3D+'s camera
    unknown = infer(
        oracle_model(toy), images, tmp_path / "c", pose_config=replace(config, steps=0), device="cpu", overlays=False
    )
    assert {(r["focal"], r["viewport"]) for r in unknown} == {(1.0, 3000.0)}


def _counting_solver(monkeypatch) -> list[int]:
    """Patch infer's solver so that each solve records how many images it was given."""
    import nemopose.eval.inference as inference_module

    solved = []

    def build(*args, **kwargs):
        solver = build_solver(*args, **kwargs)
        solve = solver.solve
        solver.solve = lambda features, *a, **k: solved.append(len(features)) or solve(features, *a, **k)
        return solver

    monkeypatch.setattr(inference_module, "build_solver", build)
    return solved


def test_infer_resumes_and_solves_only_images_without_a_row(toy, tmp_path, monkeypatch, caplog):
    caplog.set_level("INFO", logger="nemopose.eval.inference")
    solved = _counting_solver(monkeypatch)
    images = sorted((toy / "box" / "train" / "images").glob("*.png"))
    config = PoseConfig(translation=True, steps=5)
    first = infer(oracle_model(toy), images[:2], tmp_path, pose_config=config, batch_size=1, device="cpu")
    assert solved == [1, 1]
    poses = tmp_path / "poses.jsonl"
    # a run killed while writing its last row leaves a torn line: that image is solved again
    text = poses.read_text()
    poses.write_text(text + text.splitlines()[0][:40])
    again = infer(
        oracle_model(toy), images[1::-1] + [images[2]], tmp_path, pose_config=config, batch_size=1, device="cpu"
    )
    assert solved == [1, 1, 1]  # only the third image
    assert "poses.jsonl holds the poses of 2 of these 3 images already; solving the other 1" in caplog.text
    assert [r["file"] for r in again] == [str(images[1]), str(images[0]), str(images[2])]
    assert again[:2] == first[::-1]  # the finished rows are read back, not recomputed
    lines = [json.loads(line) for line in poses.read_text().splitlines() if line.endswith("}")]
    assert [r["file"] for r in lines] == [str(p) for p in images]
    # everything finished: nothing is solved, and the rows come back in input order
    assert infer(oracle_model(toy), images, tmp_path, pose_config=config, device="cpu") == [
        again[1],
        again[0],
        again[2],
    ]
    # the same file under another spelling of its path is the same image
    monkeypatch.chdir(images[0].parent)
    assert infer(oracle_model(toy), ["./" + images[0].name], tmp_path, pose_config=config, device="cpu") == [first[0]]
    assert solved == [1, 1, 1]
    # other settings into the same folder are refused, naming the field
    with pytest.raises(EvalError, match=r"infer-settings.json.*'viewport'"):
        infer(oracle_model(toy), images, tmp_path, pose_config=config, viewport=123.0, device="cpu")
    with pytest.raises(EvalError, match=r"infer-settings.json.*'pose.steps': 5 there, 6 now"):
        infer(oracle_model(toy), images, tmp_path, pose_config=PoseConfig(translation=True, steps=6), device="cpu")
    retrained = oracle_model(toy)  # same checkpoint name and step, other weights
    with torch.no_grad():
        retrained.mesh_model.clutter_features.neg_()
    with pytest.raises(EvalError, match=r"infer-settings.json.*'weights_sha256'"):
        infer(retrained, images, tmp_path, pose_config=config, device="cpu")
    lost = tmp_path / "lost"  # poses whose settings file is gone: what made them is unknown
    shutil.copytree(tmp_path, lost, ignore=shutil.ignore_patterns("lost"))
    (lost / "infer-settings.json").unlink()
    with pytest.raises(EvalError, match=r"poses.jsonl holds poses but .*infer-settings.json is missing"):
        infer(oracle_model(toy), images, lost, pose_config=config, device="cpu")
    # so are the torch solver's float32 numbers beside the numba kernels' float64 ones
    with pytest.raises(EvalError, match=r"infer-settings.json.*'pose.backend': 'numba' there, 'torch' now"):
        infer(oracle_model(toy), images, tmp_path, pose_config=replace(config, backend="torch"), device="cpu")
    # settings whose run wrote no row yet (it failed before) do not hold a folder
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    (fresh / "infer-settings.json").write_text((tmp_path / "infer-settings.json").read_text())
    assert len(infer(oracle_model(toy), images[:1], fresh, pose_config=config, viewport=123.0, device="cpu")) == 1


def test_infer_overlays_of_files_with_the_same_stem_do_not_overwrite_each_other(toy, tmp_path):
    source = sorted((toy / "box" / "train" / "images").glob("*.png"))
    for folder, image in (("a", source[0]), ("b", source[1])):
        (tmp_path / folder).mkdir()
        (tmp_path / folder / "x.png").write_bytes(image.read_bytes())
    inputs = [tmp_path / "a", tmp_path / "b", tmp_path / "a" / "x.png"]  # the last one is a repeat
    rows = infer(
        oracle_model(toy), inputs, tmp_path / "out", pose_config=PoseConfig(translation=True, steps=0), device="cpu"
    )
    assert [r["overlay"] for r in rows] == ["x_overlay.png", "x-2_overlay.png"]
    first, second = (np.asarray(Image.open(tmp_path / "out" / r["overlay"])) for r in rows)
    assert first.shape == second.shape and not np.array_equal(first, second)
    # a later run into the same folder does not take the names of the earlier overlays either
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "x.png").write_bytes(source[2].read_bytes())
    (later,) = infer(
        oracle_model(toy),
        tmp_path / "c",
        tmp_path / "out",
        pose_config=PoseConfig(translation=True, steps=0),
        device="cpu",
    )
    assert later["overlay"] == "x-3_overlay.png"
    assert np.array_equal(np.asarray(Image.open(tmp_path / "out" / "x_overlay.png")), first)


def test_infer_skips_unreadable_files_and_solves_the_rest_of_their_batch(toy, tmp_path, caplog):
    source = sorted((toy / "box" / "train" / "images").glob("*.png"))[:2]
    photos = tmp_path / "photos"
    photos.mkdir()
    good = [shutil.copy(p, photos / f"{k}_good.png") for k, p in enumerate(source)]
    data = source[0].read_bytes()
    (photos / "1_cut.png").write_bytes(data[: len(data) // 2])  # truncated
    (photos / "1_fake.jpg").write_text("not a JPEG")
    config = PoseConfig(translation=True, steps=0)
    caplog.set_level("WARNING", logger="nemopose")
    rows = infer(oracle_model(toy), photos, tmp_path / "out", pose_config=config, batch_size=4, device="cpu")
    assert [Path(r["file"]).name for r in rows] == ["0_good.png", "1_good.png"]
    assert (
        "skipped " in caplog.text and "1_fake.jpg: not a readable image" in caplog.text and "1_cut.png" in caplog.text
    )
    assert "2 of the 4 files are not readable images and have no pose" in caplog.text
    lines = (tmp_path / "out" / "poses.jsonl").read_text().splitlines()
    assert [Path(json.loads(line)["file"]).name for line in lines] == ["0_good.png", "1_good.png"]
    # the skipped files have no row, so a rerun tries them again (once fixed, they are solved)
    shutil.copy(good[0], photos / "1_cut.png")
    again = infer(oracle_model(toy), photos, tmp_path / "out", pose_config=config, batch_size=4, device="cpu")
    assert [Path(r["file"]).name for r in again] == ["0_good.png", "1_cut.png", "1_good.png"]
    # overlay names go to the files read: an unreadable x.jpg does not push b/x.png to x-2
    (photos / "b").mkdir()
    (photos / "a.jpg").write_text("not a JPEG")
    shutil.copy(good[0], photos / "b" / "a.png")
    (row,) = infer(
        oracle_model(toy),
        [photos / "a.jpg", photos / "b" / "a.png"],
        tmp_path / "out3",
        pose_config=config,
        device="cpu",
    )
    assert row["overlay"] == "a_overlay.png"
    # nothing readable at all is an error, not an empty result
    with pytest.raises(
        EvalError, match=r"none of the 1 input files got a pose: they are not readable images \(first: .*1_fake.jpg\)"
    ):
        infer(oracle_model(toy), [photos / "1_fake.jpg"], tmp_path / "out2", pose_config=config, device="cpu")


def test_infer_command_exits_with_1_when_files_were_skipped(tmp_path, monkeypatch):
    import nemopose.eval.inference as inference_module
    from nemopose.eval import InferRows

    photos = tmp_path / "photos"
    photos.mkdir()
    for name in ("a.png", "b.png", "c.png"):
        Image.new("RGB", (8, 8)).save(photos / name)
    row = dict(file="", azimuth_deg=1.0, elevation_deg=2.0, theta_deg=3.0, distance=5.0, subtype=0)
    told = dict(objects=3, files=3, by_object=False, boxed=False)  # what infer tells of the three files
    monkeypatch.setattr(
        inference_module,
        "infer",
        lambda ckpt, inputs, out, **kw: InferRows([dict(row, file=str(photos / "a.png"))], earlier=[False], **told),
    )
    ckpt = tmp_path / "model.pt"
    ckpt.write_text("x")
    result = CliRunner().invoke(main, ["infer", "--checkpoint", str(ckpt), str(photos), "--out", str(tmp_path / "o")])
    assert result.exit_code == 1, result.output
    assert "a.png: azimuth 1.0" in result.output
    assert "2 of the 3 files are not readable images and have no pose" in result.output
    # every file solved: status 0
    every = InferRows(
        [dict(row, file=str(photos / n)) for n in ("a.png", "b.png", "c.png")], earlier=[False] * 3, **told
    )
    monkeypatch.setattr(inference_module, "infer", lambda ckpt, inputs, out, **kw: every)
    result = CliRunner().invoke(main, ["infer", "--checkpoint", str(ckpt), str(photos), "--out", str(tmp_path / "o")])
    assert result.exit_code == 0 and "not readable" not in result.output, result.output


def test_unreadable_images_include_decompression_bombs_and_are_summed_up_briefly(toy, tmp_path, monkeypatch, caplog):
    from nemopose.eval.inference import _read_rgb

    Image.new("RGB", (40, 40)).save(tmp_path / "big.png")
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 10)  # PIL refuses images over twice this
    with pytest.raises(EvalError, match=r"big.png: not a readable image"):
        _read_rgb(tmp_path / "big.png")
    monkeypatch.undo()
    photos = tmp_path / "photos"
    photos.mkdir()
    shutil.copy(sorted((toy / "box" / "train" / "images").glob("*.png"))[0], photos / "good.png")
    for k in range(7):
        (photos / f"bad{k}.jpg").write_text("not a JPEG")
    caplog.set_level("WARNING", logger="nemopose")
    infer(oracle_model(toy), photos, tmp_path / "out", pose_config=PoseConfig(translation=True, steps=0), device="cpu")
    summary = next(r.message for r in caplog.records if "have no pose" in r.message)
    assert summary.startswith("7 of the 8 files") and summary.endswith("bad4.jpg and 2 more")


def test_infer_reads_photos_upright_by_their_exif_orientation(tmp_path):
    from nemopose.eval.inference import _read_rgb

    pixels = np.zeros((10, 20, 3), dtype=np.uint8)
    pixels[:, :5] = 255  # a white band at the left of the stored image
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90 degrees clockwise to display", as phones write it
    Image.fromarray(pixels).save(tmp_path / "phone.jpg", exif=exif, quality=95)
    upright = _read_rgb(tmp_path / "phone.jpg")
    assert upright.shape == (20, 10, 3)
    assert upright[:5].mean() > 200 and upright[8:].mean() < 50  # the band is now at the top


def test_infer_scales_16_bit_grey_images_and_lists_the_common_formats(tmp_path, caplog):
    from nemopose.eval.inference import _read_rgb, image_files

    grey = np.arange(4 * 6, dtype=np.uint16).reshape(4, 6) * 2849  # 0 .. 65527
    Image.fromarray(grey).save(tmp_path / "depth16.png")
    assert Image.open(tmp_path / "depth16.png").mode.startswith("I")
    rgb = _read_rgb(tmp_path / "depth16.png")
    assert rgb.dtype == np.uint8 and rgb.shape == (4, 6, 3)
    assert np.array_equal(rgb[..., 0], np.round(grey / 257.0).astype(np.uint8))  # scaled, not clipped to white
    assert np.array_equal(rgb[..., 0], rgb[..., 2])
    Image.fromarray(np.full((3, 3), 0.5, dtype=np.float32)).save(tmp_path / "float.tif")
    with pytest.raises(EvalError, match=r"float.tif: not a readable image \(32-bit float images are not supported"):
        _read_rgb(tmp_path / "float.tif")
    # a folder yields the same formats as naming the files one by one
    folder = tmp_path / "photos"
    folder.mkdir()
    for name in ("a.webp", "b.BMP", "c.tiff", "d.jpg"):
        Image.fromarray(np.zeros((4, 4, 3), dtype=np.uint8)).save(folder / name)
    (folder / "notes.txt").write_text("not an image")
    (folder / ".DS_Store").write_text("hidden: not named")
    caplog.set_level("INFO", logger="nemopose")
    assert [q.name for q in image_files(folder)] == ["a.webp", "b.BMP", "c.tiff", "d.jpg"]
    assert "photos: left out 1 files without an image suffix" in caplog.text and caplog.text.rstrip().endswith(
        "notes.txt"
    )
    (tmp_path / "empty").mkdir()
    with pytest.raises(EvalError, match=r"empty: no images found \(.jpg, .jpeg, .png"):
        image_files(tmp_path / "empty")


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
@pytest.mark.parametrize("command", ["evaluate", "infer", "visualize", "baseline evaluate"])
def test_device_cuda_without_cuda_is_a_one_line_error(tmp_path, command):
    ckpt = tmp_path / "model.pt"
    ckpt.write_text("x")
    (tmp_path / "data").mkdir()
    image = tmp_path / "a.png"
    Image.new("RGB", (8, 8)).save(image)
    args = {
        "evaluate": [
            "evaluate",
            "--checkpoint",
            str(ckpt),
            "--data",
            str(tmp_path / "data"),
            "--out",
            str(tmp_path / "e"),
        ],
        "infer": ["infer", "--checkpoint", str(ckpt), str(image), "--out", str(tmp_path / "o")],
        "visualize": [
            "visualize",
            "--checkpoint",
            str(ckpt),
            "--data",
            str(tmp_path / "data"),
            "--out",
            str(tmp_path / "v"),
        ],
        "baseline evaluate": [
            "baseline",
            "evaluate",
            "--checkpoint",
            str(ckpt),
            "--data",
            str(tmp_path / "data"),
            "--out",
            str(tmp_path / "b"),
        ],
    }[command]
    result = CliRunner().invoke(main, args + ["--device", "cuda"])
    assert result.exit_code == 1 and "CUDA is not available" in result.output, result.output
    assert result.exception is None or isinstance(result.exception, SystemExit)


def test_a_loaded_model_is_solved_where_its_weights_are(toy, monkeypatch):
    from nemopose.engine import distributed
    from nemopose.eval.nemo import load_model

    # as if "auto" meant a GPU: a model loaded on the CPU still runs on the CPU
    monkeypatch.setattr(distributed, "resolve_device", lambda name, local_rank=0: torch.device("meta"))
    model = replace(oracle_model(toy), extractor=torch.nn.Conv2d(3, 8, 1))
    assert load_model(model, "auto")[1] == torch.device("cpu")
    assert load_model(model, "meta")[1] == torch.device("meta")  # asked for: as asked


def _bilinear_reference(image: np.ndarray, size, scale: float, offset) -> np.ndarray:
    """Crop pixel (v, u) samples the image at ((u + 0.5 - x0) / s, (v + 0.5 - y0) / s)
    (continuous coordinates) bilinearly, edges clamped; zero where that is outside the image."""
    H, W = size
    h, w = image.shape[:2]
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    x, y = (u - offset[0]) / scale, (v - offset[1]) / scale
    inside = (x >= 0) & (x <= w) & (y >= 0) & (y <= h)
    px, py = np.clip(x - 0.5, 0, w - 1), np.clip(y - 0.5, 0, h - 1)
    i0, j0 = np.floor(py).astype(int), np.floor(px).astype(int)
    i1, j1 = np.minimum(i0 + 1, h - 1), np.minimum(j0 + 1, w - 1)
    a, b = (py - i0)[..., None], (px - j0)[..., None]
    img = image.astype(np.float64) / 255
    out = (1 - a) * ((1 - b) * img[i0, j0] + b * img[i0, j1]) + a * ((1 - b) * img[i1, j0] + b * img[i1, j1])
    return np.where(inside[..., None], out, 0.0)


def test_box_crop_frames_the_box_at_the_training_object_size():
    from nemopose.eval.inference import box_crop

    rng = np.random.default_rng(0)
    image = (rng.random((30, 50, 3)) * 255).astype(np.uint8)
    box = [38.0, 10.0, 50.0, 18.0]  # 12 x 8, centre (44, 14), at the image's right edge
    crop, scale, (x0, y0) = box_crop(image, box, (48, 64), object_size=2.5 * math.sqrt(96))
    assert scale == pytest.approx(2.5)
    assert (44 * scale + x0, 14 * scale + y0) == pytest.approx((32, 24))  # box centre -> crop centre
    # the pixels are the image sampled through that frame (upscaled: plain bilinear)
    ref = _bilinear_reference(image, (48, 64), scale, (x0, y0))
    covered = ref.any(axis=2)
    assert covered[:, :46].all() and not covered[:, 48:].any()  # the image ends at crop x = 50 * 2.5 + x0 = 47
    inner = np.zeros_like(covered)
    inner[1:-1, 1:-1] = covered[:-2, :-2] & covered[2:, 2:]  # away from the image's edge in the crop
    assert np.abs(crop - ref)[inner].max() < 1.5 / 255
    assert crop[~covered].max() == 0.0
    # shrinking (antialiased by Pillow) keeps the frame: a bright block lands where the frame says
    marker = np.zeros((200, 300, 3), dtype=np.uint8)
    marker[100:120, 40:60] = 255
    crop, scale, (x0, y0) = box_crop(marker, [0, 0, 300, 200], (32, 64), object_size=math.sqrt(300 * 200) / 8)
    assert scale == pytest.approx(1 / 8)
    weights = crop[..., 0]
    v, u = np.mgrid[0:32, 0:64] + 0.5
    centroid = ((weights * u).sum() / weights.sum(), (weights * v).sum() / weights.sum())
    assert centroid == pytest.approx((50 * scale + x0, 110 * scale + y0), abs=0.05)
    # an image edge within rounding of a crop pixel's edge still fills that pixel (no black column)
    edge = np.full((100, 50, 3), 200, dtype=np.uint8)  # the image's width fills the crop: x0 = 7e-15
    crop, scale, (x0, y0) = box_crop(edge, [0, 0, 50, 100], (96, 96), object_size=96 / 50 * math.sqrt(50 * 100))
    assert 0 < x0 < 1e-12 and (crop[48, [0, 95]] > 0.7).all()
    for bad, needle in (
        ([1, 2, 3], "four finite"),
        ([5, 0, 5, 10], "x2 > x1"),
        ([0, 0, float("nan"), 1], "four finite"),
        ([True, 0, 5, 5], "four finite"),
        ([400, 0, 500, 10], "does not overlap the 300 x 200 image"),
        # issue 28: boxes that frame nothing sensible were accepted without a word
        ([10, 10, 10.001, 10.001], r"box \[10.0, 10.0, 10.001, 10.001\] is 0.001 x 0.001 pixels; .* at least 1 pixel"),
        ([-1e9, -1e9, 1e9, 1e9], r"reaches more than the image's size beyond the edges of the 300 x 200 image"),
        ([0, 0, 301, 401], "reaches more than"),
    ):
        with pytest.raises(EvalError, match=needle):
            box_crop(marker, bad, (32, 64), 10.0)
    box_crop(marker, [-290, -190, 590, 390], (32, 64), 10.0)  # a box a little beyond the edges is a box


def _photos_of_training_crops(toy, folder: Path, margin=(25, 13)):
    """Each training crop pasted into a larger black photo at ``margin`` (x, y), and a box
    centred on the crop's centre, of the size ``object_size`` below: framing the box then
    gives back the training crop exactly (scale 1, whole-pixel offset)."""
    records = read_records(toy / "box" / "train" / "records.jsonl")
    folder.mkdir()
    dx, dy = margin
    half = 30.0
    boxes = {}
    for record in records:
        crop = np.asarray(Image.open(toy / "box" / "train" / "images" / f"{record.id}.png").convert("RGB"))
        H, W = crop.shape[:2]
        photo = np.zeros((H + 2 * dy + 7, W + 2 * dx + 11, 3), dtype=np.uint8)
        photo[dy : dy + H, dx : dx + W] = crop
        Image.fromarray(photo).save(folder / f"{record.id}.png")
        boxes[f"{record.id}.png"] = [W / 2 + dx - half, H / 2 + dy - half, W / 2 + dx + half, H / 2 + dy + half]
    return records, boxes, 2 * half


def test_infer_crops_around_given_boxes(toy, tmp_path, caplog):
    from nemopose.eval.inference import read_boxes
    from nemopose.eval.metrics import pose_errors

    records, boxes, size = _photos_of_training_crops(toy, tmp_path / "photos")
    # an image without a box is fitted whole: here a training crop itself, which the oracle knows
    shutil.copy(toy / "box" / "train" / "images" / f"{records[0].id}.png", tmp_path / "photos" / "extra.png")
    csv = tmp_path / "photos" / "boxes.csv"
    csv.write_text("file,x1,y1,x2,y2\n" + "".join(f"{f},{','.join(map(str, b))}\n" for f, b in boxes.items()))
    model = replace(oracle_model(toy), object_size=size)
    config = PoseConfig(translation=True, steps=150)
    caplog.set_level("INFO", logger="nemopose")
    rows = infer(
        model,
        tmp_path / "photos",
        tmp_path / "out",
        pose_config=config,
        viewport=records[0].viewport,
        device="cpu",
        boxes=csv,
    )
    assert "1 of the 4 images have no box: they are fitted into the crop whole" in caplog.text
    by_name = {Path(r["file"]).name: r for r in rows}
    assert by_name["extra.png"]["box"] is None
    for record in records:
        row = by_name[f"{record.id}.png"]
        assert row["box"] == boxes[f"{record.id}.png"]
        err = pose_errors(
            ([row["azimuth"]], [row["elevation"]], [row["theta"]]),
            ([record.azimuth], [record.elevation], [record.theta]),
        )
        assert math.degrees(err.item()) < 8.0  # as on the crops themselves (test above): the oracle saw its crop
        # the object centre, in the photo's pixels: the annotated principal point moved by the margin
        assert np.allclose(row["centre"], np.add(record.principal, (25, 13)), atol=4.0)
    # the same boxes as JSON lines, or as a mapping, give the same rows; in memory too
    jsonl = tmp_path / "boxes.jsonl"
    jsonl.write_text("".join(json.dumps({"file": f"photos/{f}", "box": b}) + "\n" for f, b in boxes.items()))
    assert read_boxes(jsonl) == read_boxes(csv)
    files = [tmp_path / "photos" / f for f in boxes]
    again = infer(
        model,
        files,
        tmp_path / "out2",
        pose_config=config,
        viewport=records[0].viewport,
        device="cpu",
        overlays=False,
        boxes={str(f): boxes[f.name] for f in files},
    )
    assert [r["azimuth"] for r in again] == [by_name[f.name]["azimuth"] for f in files]
    memory = estimate_poses(
        model,
        [Image.open(f) for f in files],
        boxes=np.array([boxes[f.name] for f in files]),
        pose_config=config,
        viewport=records[0].viewport,
        device="cpu",
    )  # a detector's (N, 4) array
    assert [r["azimuth"] for r in memory] == [r["azimuth"] for r in again]
    with pytest.raises(
        EvalError, match=r"boxes\[0\]: expected a box \[x1, y1, x2, y2\] of four finite numbers; got '1234'"
    ):
        estimate_poses(model, [Image.open(files[0])], boxes=["1234"], device="cpu")
    with pytest.raises(EvalError, match=r"names a file given already under another name"):
        infer(
            model,
            files,
            tmp_path / "out4",
            device="cpu",
            boxes={str(files[0]): [0, 0, 5, 5], f"{files[0].parent}/./{files[0].name}": [0, 0, 6, 6]},
        )
    # other boxes into the same folder are refused
    moved = {k: [v[0] + 1, *v[1:]] for k, v in boxes.items()}
    with pytest.raises(
        EvalError, match=r"poses.jsonl: .* was solved with box \[.*\] there, \[.*\] now; use another --out"
    ):
        infer(
            model,
            files,
            tmp_path / "out2",
            pose_config=config,
            viewport=records[0].viewport,
            device="cpu",
            boxes={str(tmp_path / "photos" / k): v for k, v in moved.items()},
            overlays=False,
        )
    # a checkpoint without the training object size needs one given
    with pytest.raises(EvalError, match=r"does not record its training crops' object size.*--object-size"):
        infer(oracle_model(toy), files, tmp_path / "out3", pose_config=config, device="cpu", boxes=csv)
    assert (
        len(
            infer(
                oracle_model(toy),
                files[:1],
                tmp_path / "out3",
                pose_config=replace(config, steps=0),
                device="cpu",
                boxes=csv,
                object_size=size,
            )
        )
        == 1
    )


def test_infer_solves_each_of_several_boxes_in_one_image(toy, tmp_path, caplog, monkeypatch):
    """Two training crops side by side in one photo, a box around each: two rows (objects
    0 and 1), each the pose of its own crop; a rerun solves nothing again."""
    records = read_records(toy / "box" / "train" / "records.jsonl")
    crops = [np.asarray(Image.open(toy / "box" / "train" / "images" / f"{r.id}.png").convert("RGB")) for r in records]
    H, W = crops[0].shape[:2]
    (tmp_path / "photos").mkdir()
    photo = np.zeros((H + 20, 2 * W + 30, 3), dtype=np.uint8)
    photo[10 : 10 + H, 10 : 10 + W] = crops[1]  # object 0 on the left
    photo[10 : 10 + H, 20 + W : 20 + 2 * W] = crops[0]  # object 1 on the right
    Image.fromarray(photo).save(tmp_path / "photos" / "two.png")
    shutil.copy(toy / "box" / "train" / "images" / f"{records[2].id}.png", tmp_path / "photos" / "one.png")
    half = 30.0  # boxes of 60 x 60 around each crop's centre: framed at scale 1, the crop itself
    box_at = lambda x, y: [x - half, y - half, x + half, y + half]  # noqa: E731
    left, right = box_at(10 + W / 2, 10 + H / 2), box_at(20 + 1.5 * W, 10 + H / 2)
    csv = tmp_path / "photos" / "boxes.csv"
    csv.write_text("file,x1,y1,x2,y2\n" + "".join(f"two.png,{','.join(map(str, b))}\n" for b in (left, right)))
    model = replace(oracle_model(toy), object_size=2 * half)
    config = PoseConfig(translation=True, steps=150)
    caplog.set_level("INFO", logger="nemopose")
    rows = infer(
        model,
        tmp_path / "photos",
        tmp_path / "out",
        pose_config=config,
        viewport=records[0].viewport,
        device="cpu",
        boxes=csv,
        batch_size=1,
    )  # one object per batch: the photo is read for each
    assert [(Path(r["file"]).name, r["object"]) for r in rows] == [("one.png", 0), ("two.png", 0), ("two.png", 1)]
    assert [r["box"] for r in rows] == [None, left, right]
    assert [r["overlay"] for r in rows] == ["one_overlay.png", "two_obj0_overlay.png", "two_obj1_overlay.png"]
    assert all((tmp_path / "out" / r["overlay"]).is_file() for r in rows)
    for row, record in zip(rows, (records[2], records[1], records[0])):
        err = pose_errors_deg(row, record)
        assert err < 8.0, (row["object"], err)
    assert np.allclose(rows[2]["centre"], np.add(records[0].principal, (20 + W, 10)), atol=4.0)
    # the whole photo with both objects: named by both rows of two.png, drawn where their boxes are
    from nemopose.eval.inference import _photo_camera

    assert [r["photo_overlay"] for r in rows] == [None, "two_poses.png", "two_poses.png"]
    drawn = np.asarray(Image.open(tmp_path / "out" / "two_poses.png").convert("RGB"))
    assert drawn.shape == photo.shape and not np.array_equal(drawn, photo)
    for row in rows[1:]:
        camera = _photo_camera(row, 2 * half)
        mesh = model.meshes[row["subtype"]]
        points = camera.to_pixels(mesh.vertices.double())[0, :, :2].numpy()
        centre = camera.to_pixels(torch.zeros(1, 3, dtype=torch.float64))[0, 0, :2].numpy()
        assert np.allclose(centre, row["centre"], atol=1e-6)  # the object centre projects to its centre in the photo
        x1, y1, x2, y2 = row["box"]
        # the mesh's extent in the photo is that of the crop's object: about the size of the pasted crop
        assert points[:, 0].min() > x1 - W and points[:, 0].max() < x2 + W and points[:, 1].min() > y1 - H
        assert 0.3 * W < np.ptp(points[:, 0]) < 1.5 * W
        changed = np.abs(drawn.astype(int) - photo.astype(int)).sum(axis=2) > 0
        inside = changed[int(y1) : int(y2), int(x1) : int(x2)]
        assert inside.mean() > 0.5  # the mesh covers the middle of its box
    # a rerun solves nothing again and returns the same rows
    lines = (tmp_path / "out" / "poses.jsonl").read_text().count("\n")
    again = infer(
        model,
        tmp_path / "photos",
        tmp_path / "out",
        pose_config=config,
        viewport=records[0].viewport,
        device="cpu",
        boxes=csv,
    )
    assert again == rows and (tmp_path / "out" / "poses.jsonl").read_text().count("\n") == lines
    assert "holds the poses of 3 of these 3 objects already; solving the other 0" in caplog.text
    # a boxes file that grew (a resumed `detect`) resumes: only the new object is solved
    first = {str((tmp_path / "photos" / "two.png").resolve()): [left]}
    quick = replace(config, steps=0)
    infer(
        model,
        tmp_path / "photos" / "two.png",
        tmp_path / "out1",
        pose_config=quick,
        device="cpu",
        boxes=first,
        overlays=False,
    )
    grown = {str((tmp_path / "photos" / "two.png").resolve()): [left, right]}
    rows1 = infer(
        model,
        tmp_path / "photos" / "two.png",
        tmp_path / "out1",
        pose_config=quick,
        device="cpu",
        boxes=grown,
        overlays=False,
    )
    assert [r["object"] for r in rows1] == [0, 1] and (tmp_path / "out1" / "poses.jsonl").read_text().count("\n") == 2
    # a box that changed under a finished row is refused, naming the row
    moved = {str((tmp_path / "photos" / "two.png").resolve()): [[left[0] + 1, *left[1:]], right]}
    with pytest.raises(
        EvalError, match=r"poses.jsonl: .*two.png object 0 was solved with box \[.*\] there, \[.*\] now"
    ):
        infer(
            model,
            tmp_path / "photos" / "two.png",
            tmp_path / "out1",
            pose_config=quick,
            device="cpu",
            boxes=moved,
            overlays=False,
        )
    # in memory: an entry per image, each one box, several ((K, 4) arrays) or none (K = 0)
    images = [Image.open(tmp_path / "photos" / "two.png"), Image.open(tmp_path / "photos" / "one.png")]
    memory = estimate_poses(
        model,
        images,
        boxes=[np.array([left, right]), np.zeros((0, 4))],
        pose_config=config,
        viewport=records[0].viewport,
        device="cpu",
    )
    assert [(r["image"], r["object"]) for r in memory] == [(0, 0), (0, 1)]
    assert [r["azimuth"] for r in memory] == [r["azimuth"] for r in rows[1:]]
    # one box as four 0-d tensors (list(detections["boxes"][0])) is one box, not four
    as_tensors = estimate_poses(
        model,
        images[:1],
        boxes=[list(torch.tensor(left))],
        pose_config=replace(config, steps=0),
        viewport=records[0].viewport,
        device="cpu",
    )
    assert [(r["object"], r["box"]) for r in as_tensors] == [(0, left)]
    whole = estimate_poses(
        model, images[1:], boxes=[None], pose_config=config, viewport=records[0].viewport, device="cpu"
    )
    assert [(r["image"], r["object"], r["box"]) for r in whole] == [(0, 0, None)]
    with pytest.raises(EvalError, match=r"boxes\[0\]\[1\]: expected x2 > x1"):
        estimate_poses(model, images, boxes=[[left, [5, 5, 1, 9]], None], device="cpu")
    with pytest.raises(EvalError, match=r"boxes\[0\]\[1\]: box .* does not overlap"):
        estimate_poses(model, images, boxes=[[left, [900, 0, 999, 9]], None], device="cpu")
    # a box that misses its image skips that object only; the CLI names the objects and exits with 1
    mixed = tmp_path / "photos" / "mixed.csv"
    mixed.write_text(f"file,x1,y1,x2,y2\ntwo.png,{','.join(map(str, left))}\ntwo.png,900,0,999,9\n")
    kept = infer(
        model,
        tmp_path / "photos" / "two.png",
        tmp_path / "out2",
        pose_config=replace(config, steps=0),
        device="cpu",
        boxes=mixed,
        overlays=False,
    )
    assert [r["object"] for r in kept] == [0]
    assert "two.png object 1: box [900.0, 0.0, 999.0, 9.0] does not overlap" in caplog.text
    assert "1 of the 2 objects are not readable images (or their box misses them) and have no pose" in caplog.text
    # the command line (the oracle model in place of a checkpoint file): objects named, status 1 for the skipped one
    import nemopose.eval.inference as inference_module

    monkeypatch.setattr(inference_module, "infer", lambda ckpt, inputs, out, **kw: infer(model, inputs, out, **kw))
    result = CliRunner().invoke(
        main,
        [
            "infer",
            "--checkpoint",
            str(csv),
            str(tmp_path / "photos" / "two.png"),
            "--out",
            str(tmp_path / "out3"),
            "--boxes",
            str(mixed),
            "--steps",
            "0",
            "--no-overlays",
        ],
    )
    assert result.exit_code == 1, result.output
    assert "two.png object 0: azimuth" in result.output and "earlier run" not in result.output
    assert "1 of the 2 objects are not readable images (or their box misses them) and have no pose" in result.output
    again = CliRunner().invoke(
        main,
        [
            "infer",
            "--checkpoint",
            str(csv),
            str(tmp_path / "photos" / "two.png"),
            "--out",
            str(tmp_path / "out3"),
            "--boxes",
            str(mixed),
            "--steps",
            "0",
            "--no-overlays",
        ],
    )
    assert "subtype 0 (solved by an earlier run)" in again.output  # a rerun tells the poses it found on file
    # every image said to hold nothing (as `detect` writes it): nothing to solve, and no file claimed
    nothing = tmp_path / "photos" / "nothing.jsonl"
    nothing.write_text('{"file": "two.png", "boxes": [], "scores": [], "labels": []}\n')
    result = CliRunner().invoke(
        main,
        [
            "infer",
            "--checkpoint",
            str(csv),
            str(tmp_path / "photos" / "two.png"),
            "--out",
            str(tmp_path / "out4"),
            "--boxes",
            str(nothing),
            "--no-overlays",
        ],
    )
    assert result.exit_code == 0 and "no objects to solve: every image has an empty list of boxes" in result.output
    assert not (tmp_path / "out4" / "poses.jsonl").exists()


def pose_errors_deg(row: dict, record) -> float:
    from nemopose.eval.metrics import pose_errors

    err = pose_errors(
        ([row["azimuth"]], [row["elevation"]], [row["theta"]]), ([record.azimuth], [record.elevation], [record.theta])
    )
    return math.degrees(err.item())


def test_boxes_files_are_checked_naming_the_line_and_field(toy, tmp_path, caplog):
    from nemopose.eval.inference import read_boxes

    def boxes_file(name, text):
        path = tmp_path / name
        path.write_text(text)
        return path

    cases = [
        (
            "a.csv",
            "file,x1,y1,x2\na.png,1,2,3\n",
            r"a.csv: the header must name the columns file,x1,y1,x2,y2; missing y2",
        ),
        (
            "b.csv",
            "file,x1,y1,x2,y2\na.png,1,2,x,4\n",
            r"b.csv line 2: columns x1,y1,x2,y2: expected a box .*four finite",
        ),
        (
            "c.csv",
            "file,x1,y1,x2,y2\na.png,1,2,3,4\nb.png,1,2,3,4\n./a.png,1,2,3,4.0\n",
            r"c.csv line 4: ./a.png has this box on line 2 already",
        ),
        (
            "d.jsonl",
            '{"file": "a.png", "box": [1, 2, 3, 4]}\n{"file": "b.png", "box": [1, 2, 3\n',
            r"d.jsonl line 2: not valid JSON",
        ),
        ("e.jsonl", '{"file": "a.png"}\n', r'e.jsonl line 1: expected an object with fields "file" and "box"'),
        ("f.jsonl", '{"file": 3, "box": [1, 2, 3, 4]}\n', r"f.jsonl line 1: field 'file': expected an image path"),
        ("g.jsonl", '{"file": "a.png", "box": [3, 2, 1, 4]}\n', r"g.jsonl line 1: field 'box': expected x2 > x1"),
        ("h.csv", "file,x1,y1,x2,y2\n", r"h.csv: no boxes"),
    ]
    for name, text, needle in cases:
        with pytest.raises(EvalError, match=needle):
            read_boxes(boxes_file(name, text))
    # boxes that name none of the inputs (a path taken from the wrong folder) stop the run
    records, boxes, size = _photos_of_training_crops(toy, tmp_path / "photos")
    wrong = boxes_file(
        "wrong.csv", "file,x1,y1,x2,y2\n" + "".join(f"{f},{','.join(map(str, b))}\n" for f, b in boxes.items())
    )
    model = replace(oracle_model(toy), object_size=size)
    with pytest.raises(
        EvalError,
        match=r"none of the 3 files that have boxes is one of the input images .*taken from that file's folder",
    ):
        infer(model, tmp_path / "photos", tmp_path / "out", device="cpu", boxes=wrong)
    # some unmatched: a warning; a box that misses its image: that image is skipped like an unreadable one
    name = f"{records[0].id}.png"
    rest = "".join(f"{f},{','.join(map(str, b))}\n" for f, b in boxes.items() if f != name)
    mixed = boxes_file("photos/mixed.csv", f"file,x1,y1,x2,y2\n{name},5000,0,5100,50\n{rest}not-there.png,0,0,5,5\n")
    caplog.set_level("INFO", logger="nemopose")
    rows = infer(
        model,
        tmp_path / "photos",
        tmp_path / "out",
        pose_config=PoseConfig(translation=True, steps=0),
        device="cpu",
        boxes=mixed,
    )
    assert name not in [Path(r["file"]).name for r in rows] and len(rows) == 2
    assert "1 of the 4 files that have boxes are not among the inputs" in caplog.text
    assert f"{name}: box [5000.0, 0.0, 5100.0, 50.0] does not overlap the" in caplog.text
    assert "are not readable images (or their box misses them) and have no pose" in caplog.text
    # the CLI: --object-size needs --boxes
    result = CliRunner().invoke(
        main,
        [
            "infer",
            "--checkpoint",
            str(wrong),
            str(tmp_path / "photos"),
            "--out",
            str(tmp_path / "o"),
            "--object-size",
            "40",
        ],
    )
    assert result.exit_code == 2 and "--object-size frames the boxes of --boxes" in result.output


@pytest.mark.parametrize("option", ["--focal", "--viewport", "--lr"])
def test_infinite_or_nan_numbers_are_refused_naming_the_option(tmp_path, option):
    ckpt = tmp_path / "model.pt"
    ckpt.write_text("x")
    for value in ("nan", "inf"):
        result = CliRunner().invoke(
            main, ["infer", "--checkpoint", str(ckpt), str(ckpt), "--out", str(tmp_path / "o"), option, value]
        )
        assert (
            result.exit_code == 2 and f"Invalid value for '{option}': {value} is not a finite number" in result.output
        )
