"""Photographic backgrounds and occluder fills (``SynthConfig.photos``): the pools, their
crops, the split between training and test photographs, and the errors."""

import json

import numpy as np
import pytest
from PIL import Image

from nemopose.data import PreparedDataset
from nemopose.data.format import load_mask
from nemopose.data.synthetic.generate import SynthConfig, generate_synthetic
from nemopose.data.synthetic.photos import BUNDLED_TEST, BUNDLED_TRAIN, PhotoPool, PhotoSourceError, photo_pools

RED, BLUE = (200, 30, 30), (30, 30, 200)


def _photo(path, colour, size=(96, 64), seed=0):
    """A noisy photo of one dominant colour."""
    rng = np.random.default_rng(seed)
    arr = np.clip(np.array(colour)[None, None] + rng.normal(0, 12, (size[1], size[0], 3)), 0, 255)
    Image.fromarray(arr.astype(np.uint8)).save(path)


@pytest.fixture
def red_blue(tmp_path):
    """Training photos red, test photos blue (train/ and test/ sub-folders)."""
    root = tmp_path / "photos"
    for pool, colour in (("train", RED), ("test", BLUE)):
        (root / pool).mkdir(parents=True)
        for k in range(2):
            _photo(root / pool / f"p{k}.png", colour, seed=k)
    (root / "train" / "notes.txt").write_text("not an image")  # ignored
    return root


def test_a_patch_has_the_requested_size_and_is_a_pure_function_of_the_generator():
    rng = np.random.default_rng(0)
    photo = rng.integers(0, 256, (50, 80, 3)).astype(np.uint8)
    pool = PhotoPool([photo])
    a = pool.patch(np.random.default_rng(5), 17, 41)
    b = pool.patch(np.random.default_rng(5), 17, 41)
    assert a.shape == (17, 41, 3) and a.dtype == np.uint8
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, pool.patch(np.random.default_rng(6), 17, 41))
    # a crop of the photo: its mean colour is within the gain's reach of the photo's
    assert abs(float(a.mean()) - float(photo.mean())) < 0.25 * float(photo.mean())


def test_pools_from_sub_folders_and_from_alternate_files(red_blue, tmp_path):
    pools = photo_pools(str(red_blue))
    assert len(pools["train"].photos) == 2 and len(pools["test"].photos) == 2
    assert pools["train"].photos[0][..., 0].mean() > 150 and pools["test"].photos[0][..., 2].mean() > 150
    flat = tmp_path / "flat"
    flat.mkdir()
    for k in range(3):
        _photo(flat / f"{k}.jpg", RED if k % 2 == 0 else BLUE, seed=k)
    pools = photo_pools(str(flat))
    assert len(pools["train"].photos) == 2 and len(pools["test"].photos) == 1  # 0, 2 | 1
    assert pools["test"].photos[0][..., 2].mean() > 150


def test_bad_photo_sources_are_refused_with_the_path(tmp_path):
    with pytest.raises(PhotoSourceError, match="not a folder"):
        photo_pools(str(tmp_path / "missing"))
    one = tmp_path / "one"
    one.mkdir()
    _photo(one / "a.png", RED)
    with pytest.raises(PhotoSourceError, match="no JPEG or PNG images for test"):
        photo_pools(str(one))
    broken = tmp_path / "broken"
    broken.mkdir()
    _photo(broken / "a.png", RED)
    (broken / "b.png").write_bytes(b"not a png")
    with pytest.raises(PhotoSourceError, match=r"b\.png: not a readable image"):
        photo_pools(str(broken))
    tiny = tmp_path / "tiny"
    tiny.mkdir()
    _photo(tiny / "a.png", RED)
    _photo(tiny / "b.png", RED, size=(8, 8))
    with pytest.raises(PhotoSourceError, match=r"b\.png: a photo must be at least 16 pixels"):
        photo_pools(str(tiny))


def test_training_backgrounds_and_test_images_use_different_photographs(red_blue, tmp_path):
    """Red photos behind the training objects only; blue ones behind the test objects and
    in the occluders (the polygon occluders: no cut-outs here), so no test image shows a
    training photograph."""
    out = tmp_path / "bench"
    config = SynthConfig(
        categories=("car",), n_train=2, n_test=2, seed=3, image_scale=0.25, cutout_probability=0.0,
        photos=str(red_blue),
    )  # fmt: skip
    generate_synthetic(out, config, workers=1, progress=False)
    assert json.loads((out / "synth_config.json").read_text())["photos"] == str(red_blue)

    def channel_means(split, where):
        ds = PreparedDataset(out, "car", split, mesh_type=None)
        means = []
        for i in range(len(ds)):
            rec = ds.records[i]
            image = np.asarray(Image.open(out / "car" / rec.image).convert("RGB"), dtype=np.float64)
            obj = load_mask(out / "car" / rec.object_mask)
            occ = load_mask(out / "car" / rec.occluder_mask) if rec.occluder_mask else np.zeros_like(obj)
            sel = {"background": ~obj & ~occ, "occluder": occ}[where]
            means.append(image[sel].mean(0))
        return np.array(means)

    train_bg = channel_means("train", "background")
    assert (train_bg[:, 0] > train_bg[:, 2] + 60).all()  # red
    test_bg = channel_means("test", "background")
    assert (test_bg[:, 2] > test_bg[:, 0] + 60).all()  # blue
    occ = channel_means("test_L2", "occluder")
    assert (occ[:, 2] > occ[:, 0] + 60).all()  # blue: test photographs


def test_a_missing_photo_folder_stops_the_benchmark_before_any_image(tmp_path):
    config = SynthConfig(categories=("car",), n_train=1, n_test=0, photos=str(tmp_path / "nowhere"))
    with pytest.raises(PhotoSourceError, match="nowhere"):
        generate_synthetic(tmp_path / "bench", config, workers=1, progress=False)
    assert not (tmp_path / "bench").exists()  # refused before the folder was even locked


def test_a_photo_folder_is_recorded_absolute_so_a_resume_elsewhere_finds_it(red_blue, monkeypatch):
    monkeypatch.chdir(red_blue.parent)
    config = SynthConfig(categories=("car",), photos=red_blue.name).resolved()
    assert config.photos == str(red_blue.resolve())
    assert SynthConfig(photos="bundled").resolved().photos == "bundled"


def test_sixteen_bit_photos_are_scaled_and_hidden_files_skipped(tmp_path):
    folder = tmp_path / "p"
    folder.mkdir()
    Image.fromarray((np.arange(64 * 64).reshape(64, 64) * 16).astype(np.uint16)).save(folder / "a16.png")
    _photo(folder / "b.png", RED)
    _photo(folder / "._a16.png", BLUE, size=(8, 8))  # a macOS resource file: never read
    pools = photo_pools(str(folder))
    grey = pools["train"].photos[0]
    assert grey.max() == 255 and 100 < grey.mean() < 160  # scaled to 8 bits, not clipped to white
    assert len(pools["test"].photos) == 1


def test_the_bundled_photographs_are_scikit_images_and_split_without_overlap():
    pytest.importorskip("skimage")  # in the test extras; a user without it gets the error below
    pools = photo_pools("bundled")
    assert len(pools["train"].photos) == len(BUNDLED_TRAIN) == 9 and len(pools["test"].photos) == len(BUNDLED_TEST)
    assert not set(BUNDLED_TRAIN) & set(BUNDLED_TEST)
    for pool in pools.values():
        for photo in pool.photos:
            assert photo.dtype == np.uint8 and photo.ndim == 3 and photo.shape[2] == 3 and min(photo.shape[:2]) >= 16
    # no test photograph is a training one (pixel for pixel, at the same size)
    train = {(p.shape, p[::7, ::7].tobytes()) for p in pools["train"].photos}
    assert not any((p.shape, p[::7, ::7].tobytes()) in train for p in pools["test"].photos)


def test_bundled_without_scikit_image_says_what_to_install(monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_skimage(name, *args, **kwargs):
        if name == "skimage" or name.startswith("skimage."):
            raise ImportError("no skimage")
        return real_import(name, *args, **kwargs)

    photo_pools.cache_clear()
    monkeypatch.setattr(builtins, "__import__", no_skimage)
    try:
        with pytest.raises(PhotoSourceError, match="pip install scikit-image"):
            photo_pools("bundled")
    finally:
        photo_pools.cache_clear()


def test_cli_synth_takes_photos_and_names_a_bad_source(red_blue, tmp_path):
    from click.testing import CliRunner

    from nemopose.cli import main

    base = ["synth", "--categories", "car", "--n-train", "1", "--n-test", "0", "--image-scale", "0.25"]
    bad = CliRunner().invoke(main, [*base, "--out", str(tmp_path / "a"), "--photos", str(tmp_path / "nowhere")])
    assert bad.exit_code == 1 and "nowhere is not a folder" in bad.output and "Traceback" not in bad.output
    good = CliRunner().invoke(main, [*base, "--out", str(tmp_path / "b"), "--photos", str(red_blue), "--workers", "1"])
    assert good.exit_code == 0, good.output
    assert json.loads((tmp_path / "b" / "synth_config.json").read_text())["photos"] == str(red_blue)
