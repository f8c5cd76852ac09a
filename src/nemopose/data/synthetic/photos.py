"""Photographic backgrounds and occluder fills for the synthetic benchmark.

OccludedPASCAL3D+ is PASCAL3D+'s photographs with segmented MS-COCO objects pasted over
them; the procedural backgrounds and textured polygons of :mod:`.background` and
:mod:`.occlusion` are a stand-in without photographs. With a photo source
(``SynthConfig.photos``) the backgrounds are random crops of photographs and the
polygon and ellipse occluders are filled with them; the cut-out occluders stay rendered
objects of other categories.

Sources:

- ``"bundled"``: the sample photographs that scikit-image ships in its wheel (no
  download): :data:`BUNDLED_TRAIN` for the training images' backgrounds,
  :data:`BUNDLED_TEST` (other photographs) for the test images' backgrounds and for all
  occluders, so a test image shows no photograph that training saw.
- a folder: its ``train/`` and ``test/`` sub-folders when it has both, otherwise its
  images sorted by name, alternately to ``train`` and ``test``. JPEG and PNG files;
  everything else is ignored.

A photo's crop (:meth:`PhotoPool.patch`) has the requested aspect, a random size (a
quarter to the whole of the largest crop of that aspect the photo holds), position,
left-right flip and per-channel gain, so a few photographs give many backgrounds.

A folder is read when the benchmark starts: add or remove photos only between
benchmarks, never while one is resumed (the alternate split would shift).
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
from PIL import Image

__all__ = ["BUNDLED_TRAIN", "BUNDLED_TEST", "PhotoPool", "photo_pools", "PhotoSourceError"]

#: scikit-image's sample photographs used for training backgrounds (``skimage/data``).
BUNDLED_TRAIN = (
    "astronaut.png",
    "brick.png",
    "coffee.png",
    "grass.png",
    "hubble_deep_field.jpg",
    "motorcycle_left.png",
    "motorcycle_right.png",  # a stereo pair of the left one: the same pool
    "page.png",
    "rocket.jpg",
)
#: ... and those for test backgrounds and occluder fills.
BUNDLED_TEST = (
    "camera.png",
    "chelsea.png",
    "clock_motion.png",
    "coins.png",
    "gravel.png",
    "ihc.png",
    "moon.png",
    "retina.jpg",
    "text.png",
)
_SUFFIXES = (".jpg", ".jpeg", ".png")
#: Photos are stored at most this long on their longer side (the benchmark's crops are
#: smaller; it bounds memory and resize time).
_MAX_SIDE = 768


class PhotoSourceError(ValueError):
    """The photo source is missing, empty or holds an unreadable image."""


class PhotoPool:
    """Photographs to crop backgrounds and fills from.

    Args:
        photos: RGB uint8 arrays (H, W, 3), at least 16 pixels on each side.
    """

    def __init__(self, photos: list[np.ndarray]):
        if not photos:
            raise PhotoSourceError("a photo pool needs at least one photograph")
        self.photos = photos

    def patch(self, rng: np.random.Generator, h: int, w: int) -> np.ndarray:
        """A random crop of a random photo, resized to uint8 (h, w, 3)."""
        photo = self.photos[int(rng.integers(len(self.photos)))]
        H, W = photo.shape[:2]
        aspect = w / h
        # the largest crop of this aspect that fits, times a quarter to one
        ch_max = min(H, W / aspect)
        ch = ch_max * float(rng.uniform(0.25, 1.0))
        cw = ch * aspect
        y0 = float(rng.uniform(0, H - ch))
        x0 = float(rng.uniform(0, W - cw))
        img = Image.fromarray(photo).resize(
            (max(1, int(w)), max(1, int(h))), Image.Resampling.BILINEAR, box=(x0, y0, x0 + cw, y0 + ch)
        )
        out = np.asarray(img, dtype=np.float32)
        if rng.random() < 0.5:
            out = out[:, ::-1]
        gain = rng.uniform(0.8, 1.2, size=3).astype(np.float32)
        return np.clip(out * gain + 0.5, 0, 255).astype(np.uint8)


def _load(path: Path) -> np.ndarray:
    try:
        with Image.open(path) as im:
            if min(im.size) < 16:
                size = f"{im.width}x{im.height}"
                raise PhotoSourceError(f"{path}: a photo must be at least 16 pixels on each side; got {size}")
            if im.mode in ("I;16", "I;16B", "I;16L", "I"):  # 16-bit grey: scale to 8 bits, not clip
                grey = np.asarray(im, dtype=np.float64)
                im = Image.fromarray((grey / max(1.0, float(grey.max())) * 255.0).astype(np.uint8))
            im = im.convert("RGB")
            if max(im.size) > _MAX_SIDE:
                f = _MAX_SIDE / max(im.size)
                im = im.resize((max(1, round(im.width * f)), max(1, round(im.height * f))), Image.Resampling.LANCZOS)
            return np.asarray(im, dtype=np.uint8).copy()
    except (OSError, Image.DecompressionBombError) as err:
        raise PhotoSourceError(f"{path}: not a readable image ({err})") from None


def _images_in(folder: Path) -> list[Path]:
    """The folder's JPEG and PNG files by name, without hidden ones (``.x.jpg``, macOS's ``._x.jpg``)."""
    return sorted(
        p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in _SUFFIXES and not p.name.startswith(".")
    )


def _bundled_folder() -> Path:
    try:
        import skimage  # noqa: F401  (only to locate its data folder)
    except ImportError:
        raise PhotoSourceError(
            "photos='bundled' takes scikit-image's sample photographs: pip install scikit-image"
        ) from None
    from importlib.resources import files

    return Path(str(files("skimage") / "data"))


@functools.lru_cache(maxsize=4)
def photo_pools(source: str) -> dict[str, PhotoPool]:
    """``{"train": PhotoPool, "test": PhotoPool}`` of a source (module docstring); cached
    per process, since every image of a benchmark uses the same pools."""
    if source == "bundled":
        folder = _bundled_folder()
        names = {"train": BUNDLED_TRAIN, "test": BUNDLED_TEST}
        missing = [n for pool in names.values() for n in pool if not (folder / n).is_file()]
        if missing:
            raise PhotoSourceError(f"{folder}: scikit-image's sample photographs {missing} are missing")
        paths = {k: [folder / n for n in v] for k, v in names.items()}
    else:
        folder = Path(source).expanduser()
        if not folder.is_dir():
            raise PhotoSourceError(f"photos: {folder} is not a folder (nor 'bundled')")
        if (folder / "train").is_dir() and (folder / "test").is_dir():
            paths = {k: _images_in(folder / k) for k in ("train", "test")}
        else:
            every = _images_in(folder)
            paths = {"train": every[0::2], "test": every[1::2]}
        empty = [k for k, v in paths.items() if not v]
        if empty:
            raise PhotoSourceError(f"photos: {folder} has no JPEG or PNG images for {' and '.join(empty)}")
    return {k: PhotoPool([_load(p) for p in v]) for k, v in paths.items()}
