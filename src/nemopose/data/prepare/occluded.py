"""OccludedPASCAL3D+: the occluded copies of the PASCAL3D+ ImageNet val images.

Layout of the release::

    images/<cls>FGL<k>_BGL<k>/<id>.JPEG
    annotations/<cls>FGL<k>_BGL<k>/<id>.npz
    lists/<cls>FGL<k>_BGL<k>.txt            (lines "<id>.JPEG")

``.npz`` keys: ``source`` (str), ``occluder_mask`` (bool H x W, full resolution),
``mask`` (the object mask), ``box`` (float32 (6,) ``[y0, y1, x0, x1, img_h, img_w]``),
``occluder_box`` (k x 6), ``category`` and ``occluder_level`` (broken in the release,
always ``'G'``: ignored; the level comes from the folder name). The pose is the original
PASCAL3D+ annotation of the same ``<id>``.

Only the keys preparation uses are read (``occluder_mask``, ``mask``, ``box``, ``source``,
``category``), with ``allow_pickle=False``: the release's per-image files hold plain arrays
(its ``Process_anno.py`` saves one element of each grouped array per file), and an array
of pickled Python objects could run code when unpickled, so one is refused, naming the
file and the key.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..format import NPZ_READ_ERRORS, FileFieldError

__all__ = [
    "OCCLUSION_LEVELS",
    "occluded_folder",
    "OcclusionFileError",
    "OcclusionAnnotation",
    "read_occlusion_file",
    "read_occluded_list",
]

#: level -> folder suffix (FGL<k>_BGL<k>: 20-40 / 40-60 / 60-80 % of the object occluded).
OCCLUSION_LEVELS = {1: "FGL1_BGL1", 2: "FGL2_BGL2", 3: "FGL3_BGL3"}


def occluded_folder(category: str, level: int) -> str:
    """``<cls>FGL<k>_BGL<k>``, the folder / list name of a class and level."""
    return f"{category}{OCCLUSION_LEVELS[level]}"


class OcclusionFileError(FileFieldError):
    """An OccludedPASCAL3D+ ``.npz`` file or one of its arrays cannot be used."""


@dataclass(frozen=True)
class OcclusionAnnotation:
    """The parts of an OccludedPASCAL3D+ ``.npz`` that preparation uses.

    Attributes:
        occluder_mask: bool ``(H, W)`` full-resolution occluder mask.
        object_mask: bool ``(H, W)`` object mask, or None when absent / not 2-D.
        image_size: ``(H, W)`` from ``box[4:6]``, or None.
        source: the original image path the file names, or None.
        category: the class the file names, or None.
    """

    occluder_mask: np.ndarray
    object_mask: np.ndarray | None
    image_size: tuple[int, int] | None
    source: str | None
    category: str | None


def _text(value) -> str | None:
    array = np.asarray(value)
    if array.size != 1:
        return None
    item = array.reshape(-1)[0]
    if isinstance(item, bytes):
        item = item.decode("utf-8", errors="replace")
    return str(item) if isinstance(item, (str, np.str_)) else None


def _mask(value) -> np.ndarray | None:
    array = np.asarray(value)
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[:, :, 0]
    if array.ndim != 2 or array.size == 0 or array.dtype.kind not in "biuf":
        return None
    if array.dtype.kind == "b":
        return array
    # A grey mask (0-255, or a soft 0-1 float one) is cut at half its range: its
    # anti-aliased rim is not object. Anything else (0/1, labels such as 0/2, a soft mask
    # that never reaches half) counts every nonzero value, so no mask comes out empty.
    top = float(array.max())
    full = 255.0 if top > 1.0 else 1.0
    grey = top > full / 2 and (array.dtype.kind == "f" or top > 127)
    return array > full / 2 if grey else array != 0


def read_occlusion_file(path) -> OcclusionAnnotation:
    """Read one OccludedPASCAL3D+ annotation.

    Raises:
        OcclusionFileError: unreadable file, or no usable ``occluder_mask``.
    """
    path = Path(path)
    if not path.is_file():
        raise OcclusionFileError(path, "the .npz file does not exist")
    arrays, keys = _read_arrays(path, ("occluder_mask", "mask", "box", "source", "category"))
    if "occluder_mask" not in arrays:
        raise OcclusionFileError(path, f"missing; the file has {keys}", "occluder_mask")
    occluder = _mask(arrays["occluder_mask"])
    if occluder is None:
        shape = np.asarray(arrays["occluder_mask"]).shape
        raise OcclusionFileError(path, f"expected a 2-D boolean mask; got shape {shape}", "occluder_mask")
    image_size = None
    if "box" in arrays:
        box = np.asarray(arrays["box"])
        if box.dtype.kind in "iuf" and box.size >= 6:
            h, w = float(box.reshape(-1)[4]), float(box.reshape(-1)[5])
            if h > 0 and w > 0:
                image_size = (int(round(h)), int(round(w)))
    return OcclusionAnnotation(
        occluder_mask=occluder,
        object_mask=_mask(arrays["mask"]) if "mask" in arrays else None,
        image_size=image_size,
        source=_text(arrays["source"]) if "source" in arrays else None,
        category=_text(arrays["category"]) if "category" in arrays else None,
    )


def _read_arrays(path: Path, wanted: tuple[str, ...]) -> tuple[dict, list[str]]:
    """The arrays ``wanted`` that the ``.npz`` file holds (others are not read), and all its
    keys; OcclusionFileError naming the key of an array of pickled objects, which is not
    unpickled (``allow_pickle=False``: unpickling runs whatever code the pickle names)."""
    arrays = {}
    try:
        with np.load(path, allow_pickle=False) as data:
            keys = sorted(data.files)
            for key in wanted:
                if key not in data.files:
                    continue
                try:
                    arrays[key] = data[key]
                except ValueError as err:
                    if "allow_pickle" not in str(err):
                        raise
                    raise OcclusionFileError(
                        path,
                        "holds pickled Python objects (an object array), which nemopose does not unpickle since "
                        "unpickling can run code; OccludedPASCAL3D+ files hold plain arrays",
                        key,
                    ) from None
    except OcclusionFileError:
        raise
    except NPZ_READ_ERRORS as err:
        raise OcclusionFileError(path, f"cannot read the .npz file ({type(err).__name__}: {err})") from None
    return arrays, keys


def read_occluded_list(path) -> list[tuple[str, str]]:
    """``(id, file name)`` of each line of a ``lists/<cls>FGL<k>_BGL<k>.txt``, in order.

    Lines are ``<id>.JPEG``; the id is the name without its extension. A line without an
    extension is taken as an id (``<id>.JPEG``). Blank lines are skipped.
    A line that is not a plain file name (a path: it would read outside the release) is
    refused, naming the file and line.
    """
    items = []
    for number, line in enumerate(Path(path).read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        name = line.strip()
        if not name:
            continue
        if not is_plain_file_name(name):
            raise ValueError(f"{path}, line {number}: expected a plain image file name; got {name!r}")
        items.append((Path(name).stem, name) if Path(name).suffix else (name, f"{name}.JPEG"))
    return items


def is_plain_file_name(name: str) -> bool:
    """Whether ``name`` names a file inside its folder: no separator (``/`` or ``\\``), not
    ``.`` or ``..``, not empty."""
    return bool(name) and "/" not in name and "\\" not in name and name not in (".", "..")
