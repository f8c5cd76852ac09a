"""``nemopose synth`` end to end on a tiny benchmark: determinism, resume, splits, bands,
re-projection of the stored CAD meshes, loader round trip and the CLI."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

import nemopose.data.synthetic.generate as generate_module
from nemopose.cli import main
from nemopose.data import PreparedDataset, collate, read_manifest, read_records
from nemopose.data.format import OCCLUSION_BANDS, STANDARD_SPLITS, azimuth_is_seen, load_mask
from nemopose.data.synthetic.generate import SynthConfig, SynthConfigMismatch, generate_synthetic
from nemopose.geometry import PascalCamera
from nemopose.render import rasterize_mesh

CATEGORY = "car"
# Cut-outs of other categories are exercised in test_synth_components / test_synth_render.
CONFIG = dict(categories=(CATEGORY,), n_test=2, seed=11, cutout_probability=0.0)


def files(root: Path) -> dict:
    """Every image, mask and records file below root -> its bytes."""
    out = {}
    for path in sorted(root.rglob("*")):
        if path.suffix in (".jpg", ".png", ".jsonl") and not path.name.startswith("."):
            out[str(path.relative_to(root))] = path.read_bytes()
    return out


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """Run A: one process, 1 train image, then resumed with 3; run B: fresh, 2 workers."""
    base = tmp_path_factory.mktemp("synth")
    a, b = base / "a", base / "b"
    generate_synthetic(a, SynthConfig(n_train=1, **CONFIG), workers=1, progress=False)
    calls = []
    original = generate_module._make_task

    def counting(out, config, category, split, index):
        calls.append((split, index))
        return original(out, config, category, split, index)

    generate_module._make_task = counting
    try:
        generate_synthetic(a, SynthConfig(n_train=3, **CONFIG), workers=1, progress=False)
    finally:
        generate_module._make_task = original
    generate_synthetic(b, SynthConfig(n_train=3, **CONFIG), workers=2, progress=False)
    return a, b, calls


def test_fixed_seed_is_deterministic_across_workers_and_resume(made):
    a, b, calls = made
    # The resumed run made only the two new train images.
    assert sorted(calls) == [("train", 1), ("train", 2)]
    fa, fb = files(a), files(b)
    assert fa.keys() == fb.keys() and len(fa) > 10
    for name in fa:
        assert fa[name] == fb[name], name
    # A different seed gives different images.
    other = a.parent / "c"
    generate_synthetic(
        other, SynthConfig(n_train=1, categories=(CATEGORY,), n_test=0, seed=12), workers=1, progress=False
    )
    assert (other / CATEGORY / "train/images/train_000000.jpg").read_bytes() != fa[
        f"{CATEGORY}/train/images/train_000000.jpg"
    ]


def test_manifest_splits_and_meshes(made):
    a, _, _ = made
    manifest = read_manifest(a)
    info = manifest.categories[CATEGORY]
    assert set(STANDARD_SPLITS) <= set(info.splits)
    assert info.splits["train"] == 3 and all(info.splits[s] == 2 for s in ("test", "test_L1", "test_L2", "test_L3"))
    assert info.crop_size == (256, 672) and info.meshes["cad"] == info.num_subtypes == info.meshes["multi_cuboid"]
    assert info.meshes["single_cuboid"] == 1
    assert manifest.created["tool"] == "nemopose synth" and manifest.created["settings"]["seed"] == 11
    root = a / CATEGORY
    test = read_records(root / "test/records.jsonl")
    for level in (1, 2, 3):
        occluded = read_records(root / f"test_L{level}/records.jsonl")
        assert [r.id for r in occluded] == [r.id for r in test]
        for r0, r in zip(test, occluded):
            assert (r.azimuth, r.elevation, r.theta, r.distance, r.cad_index, r.box) == (
                r0.azimuth,
                r0.elevation,
                r0.theta,
                r0.distance,
                r0.cad_index,
                r0.box,
            )
            assert r.level == level and r.image != r0.image and r.object_mask == r0.object_mask
    train = read_records(root / "train/records.jsonl")
    seen = read_records(root / "train_seen/records.jsonl")
    assert [r.id for r in seen] == [r.id for r in train if azimuth_is_seen(r.azimuth)]
    ts, tu = read_records(root / "test_seen/records.jsonl"), read_records(root / "test_unseen/records.jsonl")
    assert sorted(r.id for r in ts + tu) == sorted(r.id for r in test)
    assert all(azimuth_is_seen(r.azimuth) for r in ts) and not any(azimuth_is_seen(r.azimuth) for r in tu)


def test_occlusion_ratios_fall_in_their_bands_and_match_the_masks(made):
    a, _, _ = made
    root = a / CATEGORY
    for level in (1, 2, 3):
        for r in read_records(root / f"test_L{level}/records.jsonl"):
            lo, hi = OCCLUSION_BANDS[level]
            assert lo <= r.occlusion <= hi
            obj = load_mask(root / r.object_mask)
            occ = load_mask(root / r.occluder_mask)
            assert r.occlusion == pytest.approx((obj & occ).sum() / obj.sum(), abs=1e-9)
    for r in read_records(root / "test/records.jsonl"):
        assert r.level == 0 and r.occlusion == 0.0 and r.occluder_mask is None


def test_annotated_pose_reprojects_the_stored_cad_onto_the_object_mask(made):
    """The stored CAD is the subtype prototype while each image shows a varied instance of
    it (the exact instance re-projects with IoU > 0.95, see test_synth_render), so the
    IoU is high on average and clearly above that of a wrong pose."""
    a, _, _ = made

    def iou(s, mesh, d_azimuth):
        cam = PascalCamera(
            azimuth=torch.tensor([s["azimuth"] + d_azimuth], dtype=torch.float64),
            elevation=torch.tensor([s["elevation"]], dtype=torch.float64),
            theta=torch.tensor([s["theta"]], dtype=torch.float64),
            distance=torch.tensor([s["distance"]], dtype=torch.float64),
            principal=s["principal"][None].double(),
            focal=s["focal"],
            viewport=s["viewport"],
        )
        m = rasterize_mesh(mesh.vertices.double(), mesh.faces, cam, s["image"].shape[1:]).mask[0]
        obj = s["object_mask"]
        return float((m & obj).sum()) / float((m | obj).sum())

    right, wrong = [], []
    for split in ("train", "test"):
        ds = PreparedDataset(a, CATEGORY, split, mesh_type="cad")
        for i in range(len(ds)):
            s = ds[i]
            mesh = ds.meshes()[s["mesh_index"]]
            right.append(iou(s, mesh, 0.0))
            wrong.append(iou(s, mesh, math.pi / 2))
            assert s["visible"].sum() > 20
    assert min(right) > 0.4 and np.mean(right) > 0.65, right
    assert np.mean(right) > np.mean(wrong) + 0.15, (right, wrong)


def test_loader_round_trip_over_all_splits(made):
    a, _, _ = made
    for split in STANDARD_SPLITS:
        ds = PreparedDataset(a, CATEGORY, split, mesh_type="single_cuboid")
        records = read_records(a / CATEGORY / split / "records.jsonl")
        assert len(ds) == len(records)
        if not len(ds):
            continue
        batch = collate([ds[i] for i in range(len(ds))])
        assert batch["image"].shape[1:] == (3, 256, 672)
        assert batch["id"] == [r.id for r in records]
        np.testing.assert_allclose(batch["azimuth"].numpy(), [r.azimuth for r in records], rtol=1e-6)
        assert batch["has_object_mask"].all()
        level = {"test_L1": 1, "test_L2": 2, "test_L3": 3}.get(split, 0)
        assert (batch["level"] == level).all()
        assert batch["occluder_mask"].any() == (level > 0)
        # Image intensities look like a photo, not a blank canvas.
        assert float(batch["image"].std()) > 0.05


def test_resume_after_an_interruption_and_settings_mismatch(made, tmp_path):
    a, _, _ = made
    out = tmp_path / "resume"
    generate_synthetic(out, SynthConfig(n_train=2, **dict(CONFIG, n_test=0)), workers=1, progress=False)
    before = files(out)
    # Simulate a crash: the manifest is gone and the progress log ends in a torn line.
    (out / "manifest.json").unlink()
    with open(out / CATEGORY / ".synth_progress.jsonl", "a") as f:
        f.write('{"split": "train", "index": 1, "rec')

    def fail(*args):
        raise AssertionError("a finished image was made again")

    original = generate_module._make_task
    generate_module._make_task = fail
    try:
        generate_synthetic(out, SynthConfig(n_train=2, **dict(CONFIG, n_test=0)), workers=1, progress=False)
    finally:
        generate_module._make_task = original
    assert files(out) == before and (out / "manifest.json").is_file()
    # the torn line was cut off when the log was opened again, not left for a later append to glue onto
    log = (out / CATEGORY / ".synth_progress.jsonl").read_text()
    assert log.endswith("\n") and all(json.loads(line)["split"] == "train" for line in log.splitlines())
    # a garbled line in the log, and an image deleted since: that image alone is made again, the same
    with open(out / CATEGORY / ".synth_progress.jsonl", "ab") as f:
        f.write(b'\xff\xfe{"split": "train"}\n')
    deleted = sorted((out / CATEGORY / "train" / "images").iterdir())[1]
    deleted.unlink()
    remade = []
    generate_module._make_task = lambda *args: remade.append(args[3:]) or original(*args)
    try:
        generate_synthetic(out, SynthConfig(n_train=2, **dict(CONFIG, n_test=0)), workers=1, progress=False)
    finally:
        generate_module._make_task = original
    assert remade == [("train", 1)] and files(out) == before
    with pytest.raises(SynthConfigMismatch, match="seed: 11 there, 5 now"):
        generate_synthetic(out, SynthConfig(n_train=2, **dict(CONFIG, n_test=0, seed=5)), workers=1, progress=False)
    # counts may grow between runs, never shrink: the records of finished images stay
    with pytest.raises(SynthConfigMismatch, match=r"holds 2 train images, so --n-train 1 would drop 1 of them"):
        generate_synthetic(out, SynthConfig(n_train=1, **dict(CONFIG, n_test=0)), workers=1, progress=False)
    assert files(out) == before
    # counted from the records themselves: a lost or corrupt manifest does not let it through
    (out / "manifest.json").write_text("{not json")
    with pytest.raises(SynthConfigMismatch, match=r"holds 2 train images"):
        generate_synthetic(out, SynthConfig(n_train=1, **dict(CONFIG, n_test=0)), workers=1, progress=False)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(SynthConfigMismatch, match="not empty"):
        generate_synthetic(foreign, SynthConfig(n_train=1, **CONFIG), workers=1, progress=False)


def test_cli_synth(made, tmp_path):
    a, _, _ = made
    runner = CliRunner()
    settings = json.loads((a / "synth_config.json").read_text())
    assert settings["n_train"] == 3
    # Same settings as run A: everything is done already, the command only rewrites the index.
    result = runner.invoke(
        main,
        [
            "synth",
            "--out",
            str(a),
            "--categories",
            CATEGORY,
            "--n-train",
            "3",
            "--n-test",
            "2",
            "--seed",
            "11",
            "--no-progress",
            "--workers",
            "1",
        ],
    )
    # Run A used cutout_probability=0, which the CLI does not expose: a settings mismatch.
    assert result.exit_code == 1 and "cutout_probability: 0.0 there, 0.4 now" in result.output
    result = runner.invoke(main, ["synth", "--out", str(tmp_path / "x"), "--categories", "car,spaceship"])
    assert result.exit_code == 1 and "unknown synthetic categories ['spaceship']" in result.output
    result = runner.invoke(
        main,
        [
            "synth",
            "--out",
            str(tmp_path / "y"),
            "--categories",
            "bottle",
            "--n-train",
            "1",
            "--n-test",
            "0",
            "--workers",
            "1",
            "--no-progress",
        ],
    )
    assert result.exit_code == 0, result.output
    assert "bottle: " in result.output and "train 1" in result.output
    assert read_manifest(tmp_path / "y").categories["bottle"].splits["train"] == 1
    assert math.isfinite(PreparedDataset(tmp_path / "y", "bottle", "train")[0]["azimuth"])


def test_preview_sheet_shows_each_level(made, tmp_path):
    from PIL import Image

    from nemopose.data.synthetic.preview import preview_sheet

    a, _, _ = made
    path = preview_sheet(a, tmp_path / "sheet.png", tile_size=(60, 160))
    sheet = np.asarray(Image.open(path).convert("RGB")).astype(int)
    assert sheet.shape == (60, 4 * 160 + 3 * 4, 3)  # one category, four levels
    tiles = [sheet[:, j * 164 : j * 164 + 160] for j in range(4)]
    # The occluded tiles differ from the clean one, more so at higher levels.
    diffs = [np.abs(t - tiles[0]).mean() for t in tiles[1:]]
    assert min(diffs) > 1.0 and diffs[2] > diffs[0]


# -- generator version 2: the occluders of OccludedPASCAL3D+ ----------------------------------


def test_cut_out_occluders_are_always_of_other_categories(tmp_path, monkeypatch):
    assert generate_module.occluder_categories("car") == ["aeroplane", "chair", "bottle"]
    seen = []
    original = generate_module.render_cutout
    monkeypatch.setattr(
        generate_module, "render_cutout", lambda g, cats, **kw: seen.append(tuple(cats)) or original(g, cats, **kw)
    )
    # a one-category benchmark: its cut-outs are still of the shape library's other categories
    generate_synthetic(
        tmp_path / "c",
        SynthConfig(categories=("car",), n_train=0, n_test=1, seed=3, cutout_probability=1.0),
        workers=1,
        progress=False,
    )
    assert seen and set(seen) == {("aeroplane", "chair", "bottle")}


def test_occluders_go_through_the_image_formation_of_the_rest(monkeypatch):
    """The occluders are pasted into the scene, then resized and given the camera response
    with the clean crop: an occluder of flat grey 200 shows as the response's lut[200] in
    the crop (not 200), with the resize's soft edges."""
    from nemopose.data.synthetic.occlusion import OcclusionResult

    def flat_grey(image, object_mask, level, rng, **kwargs):
        occluder = np.zeros(object_mask.shape, dtype=bool)
        ys, xs = np.nonzero(object_mask)
        occluder[:, : (xs.min() + xs.max()) // 2] = True  # the left half of the scene
        out = np.array(image, copy=True)
        out[occluder] = 200
        share = (occluder & object_mask).sum() / object_mask.sum()
        return OcclusionResult(out, occluder, float(share), 0.0, 1)

    monkeypatch.setattr(generate_module, "occlude", flat_grey)
    config = SynthConfig(categories=("car",), n_test=1, seed=2, noise_sd=(0.0, 0.0)).resolved()
    sample = generate_module.synthesize_sample("car", generate_module.image_rng(2, "car", "test", 0), config)
    lut = sample.photometric.lut
    assert lut[200] != 200  # this draw's response changes grey 200, so the test can tell
    for level in (1, 2, 3):
        try:
            image, occluder, _ = generate_module._occluded_copy(sample, config, "car", "test_000000", 0, level)
        except generate_module.OcclusionError:
            continue  # the half does not fall in this level's band
        inner = occluder & np.roll(occluder, 2, axis=1) & np.roll(occluder, -2, axis=1)  # away from the edge
        assert (image[inner] == lut[200]).all()
        # outside the occluder the crop is the clean one: same scene, window and response
        clean = ~(occluder | np.roll(occluder, 2, axis=1) | np.roll(occluder, -2, axis=1))
        assert np.array_equal(image[clean], sample.image[clean])
        break
    else:
        pytest.fail("no level took the half-scene occluder")


def test_a_benchmark_of_another_generator_version_is_refused(tmp_path):
    out = tmp_path / "old"
    generate_synthetic(out, SynthConfig(n_train=1, **dict(CONFIG, n_test=0)), workers=1, progress=False)
    stored = json.loads((out / "synth_config.json").read_text())
    assert stored["generator_version"] == generate_module.GENERATOR_VERSION == 2
    assert read_manifest(out).created["generator_version"] == 2
    del stored["generator_version"]  # as version 1 wrote it
    (out / "synth_config.json").write_text(json.dumps(stored))
    with pytest.raises(SynthConfigMismatch, match=r"generator version 1 .*this nemopose makes version 2"):
        generate_synthetic(out, SynthConfig(n_train=1, **dict(CONFIG, n_test=0)), workers=1, progress=False)


def test_the_occluded_splits_of_an_older_benchmark_are_flagged_when_loaded(made, tmp_path, caplog):
    import shutil

    a, _, _ = made
    old = tmp_path / "old"
    shutil.copytree(a, old)
    manifest = json.loads((old / "manifest.json").read_text())
    assert manifest["created"]["generator_version"] == 2
    PreparedDataset(old, CATEGORY, "test_L1", mesh_type=None)
    assert "generator version" not in caplog.text
    del manifest["created"]["generator_version"]  # as version 1 wrote it
    (old / "manifest.json").write_text(json.dumps(manifest))
    caplog.set_level("WARNING", logger="nemopose")
    PreparedDataset(old, CATEGORY, "test", mesh_type=None)  # the unoccluded split is the same in both versions
    assert "generator version" not in caplog.text
    PreparedDataset(old, CATEGORY, "test_L2", mesh_type=None)
    assert "made by image generator version 1 (field 'created.generator_version'), this nemopose's is 2" in caplog.text
