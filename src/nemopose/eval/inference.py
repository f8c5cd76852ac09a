"""``nemopose infer``: poses of plain images, with overlays (:func:`infer`), and of images in
memory (:func:`estimate_poses`); the boxes they take and how an image is cropped.

``infer`` takes plain images (JPEG, PNG, ...) of a trained category. Each image is scaled to fit
the model's crop (aspect kept, zero padding: :func:`letterbox`), the principal point is put at
the crop centre and the object centre is optimised too (``translation``), since nothing says
where the object is. The subtype is unknown, so every subtype's mesh is tried. The
camera is the one the model was trained with (the checkpoint's ``camera``: the
training images' median focal and viewport) unless given, else PASCAL3D+'s (focal 1,
viewport 3000); a model trained on ``synth --image-scale s`` data expects viewport
``3000 s``. Output: ``poses.jsonl`` (one line per file, or per box; angles in radians and degrees)
and ``<stem>_overlay.png`` (the crop with the mesh at the predicted pose, beside the
occluder map). A rerun into the same folder solves only the objects not yet in
``poses.jsonl``. ``estimate_poses`` does the same for images in memory (PIL images or
uint8 arrays) and returns the rows, writing nothing.

A whole photo fits the crop only when it is framed like the training crops. Given the
object's box (``boxes``: from a detector, :mod:`nemopose.eval.detect`, or drawn by hand),
the crop is instead cut around it to frame the object about as the training crops do
(:func:`box_crop`): the box centre at the crop centre, scaled so that ``sqrt`` of the box
area is the training crops' median object size (the checkpoint's ``object_size``). The
training crops are centred on the principal point and scaled by the distance, so this is
an approximation; the solved object centre (``translation``) takes up the difference.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from ..geometry import PASCAL3D_FOCAL, PASCAL3D_VIEWPORT, PascalCamera
from .figures import mesh_overlay, occluder_image, photo_overlay, save_png
from .nemo import build_solver, load_model, pose_settings_json, row_camera
from .store import EvalError, append_rows, check_settings_file, lock_out_dir, read_predictions

log = logging.getLogger(__name__)

__all__ = [
    "infer",
    "InferRows",
    "estimate_poses",
    "Framing",
    "IMAGE_SUFFIXES",
    "image_files",
    "letterbox",
    "box_crop",
    "read_boxes",
    "infer_items",
]

#: the files ``infer`` takes from a folder (a file named on its own may be any format Pillow reads)
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")


def _key(file) -> str:
    """An image's key: its resolved path, so that "photos/a.jpg" and "./photos/a.jpg" are one image."""
    return str(Path(file).resolve())


# -- crops and boxes ---------------------------------------------------------------------------


def letterbox(image: np.ndarray, size: tuple[int, int]):
    """Scale an (h, w, 3) uint8 image to fit (H, W), aspect kept, centred, zero-padded.

    The image is placed exactly (:func:`place_image`): its scaled extent is not rounded to
    whole pixels, so that the offset maps every crop point back to the image, however
    elongated the image (a 4000 x 10 photo scaled into a 64-pixel crop is 0.16 pixels tall).

    Returns:
        (H, W, 3) float RGB in [0, 1], the scale, and the ``(x0, y0)`` offset of the
        scaled image in the crop (crop pixel = original pixel * scale + offset).
    """
    H, W = size
    h, w = image.shape[:2]
    scale = min(H / h, W / w)
    x0, y0 = (W - w * scale) / 2, (H - h * scale) / 2
    return place_image(image, scale, (x0, y0), size), scale, (x0, y0)


def image_window(image_hw, scale: float, offset, size) -> tuple[int, int, int, int]:
    """``(cx0, cy0, cx1, cy1)``: the whole crop pixels that an (h, w) image scaled by
    ``scale`` and moved by ``offset`` = (x0, y0) covers in an (H, W) crop (empty when
    ``cx1 <= cx0`` or ``cy1 <= cy0``); an edge within rounding of a pixel edge counts as on it."""
    (h, w), (H, W), (x0, y0) = image_hw, size, offset
    eps = 1e-6
    cx0, cy0 = max(0, math.ceil(x0 - eps)), max(0, math.ceil(y0 - eps))
    cx1, cy1 = min(W, math.floor(x0 + w * scale + eps)), min(H, math.floor(y0 + h * scale + eps))
    return cx0, cy0, cx1, cy1


def place_image(image: np.ndarray, scale: float, offset, size) -> np.ndarray:
    """(H, W, 3) float RGB in [0, 1]: the (h, w, 3) uint8 ``image`` scaled by ``scale`` and
    moved by ``offset`` = (x0, y0) (crop pixel = image pixel * scale + offset), on zeros.
    The crop pixels it covers (:func:`image_window`) are resampled from the exact source
    rectangle they map back to."""
    from PIL import Image

    H, W = size
    h, w = image.shape[:2]
    x0, y0 = offset
    out = np.zeros((H, W, 3), dtype=np.float64)
    cx0, cy0, cx1, cy1 = image_window((h, w), scale, offset, size)
    if cx1 > cx0 and cy1 > cy0:
        source = (
            max(0.0, (cx0 - x0) / scale), max(0.0, (cy0 - y0) / scale),
            min(float(w), (cx1 - x0) / scale), min(float(h), (cy1 - y0) / scale),
        )  # fmt: skip
        resized = Image.fromarray(image).resize(
            (cx1 - cx0, cy1 - cy0), Image.Resampling.BILINEAR, box=source, reducing_gap=2.0
        )
        out[cy0:cy1, cx0:cx1] = np.asarray(resized) / 255.0
    return out


#: The least side of a box, in image pixels: a box is cropped around and scaled to the
#: training object size, so a 0.001 px box would blow up a fraction of one pixel.
MIN_BOX_SIDE = 1.0


def _check_box(box, where: str) -> tuple[float, float, float, float]:
    """``box`` as four floats ``x1 < x2``, ``y1 < y2``, sides of at least
    :data:`MIN_BOX_SIDE` pixels; EvalError naming ``where`` if not."""
    try:
        values = () if isinstance(box, (str, bytes)) else tuple(float(v) for v in box)
        if any(isinstance(v, bool) for v in box):
            values = ()
    except (TypeError, ValueError):
        values = ()
    if len(values) != 4 or not all(math.isfinite(v) for v in values):
        raise EvalError(f"{where}: expected a box [x1, y1, x2, y2] of four finite numbers; got {box!r}")
    x1, y1, x2, y2 = values
    if not (x2 > x1 and y2 > y1):
        raise EvalError(f"{where}: expected x2 > x1 and y2 > y1; got {list(values)}")
    if x2 - x1 < MIN_BOX_SIDE or y2 - y1 < MIN_BOX_SIDE:
        raise EvalError(
            f"{where}: box {list(values)} is {x2 - x1:.3g} x {y2 - y1:.3g} pixels; a box's sides are at least "
            f"{MIN_BOX_SIDE:g} pixel (boxes are in image pixels, not fractions of the image)"
        )
    return values


def box_crop(image: np.ndarray, box, size: tuple[int, int], object_size: float):
    """Cut an (H, W) crop from an (h, w, 3) uint8 image that frames ``box`` about as the
    training crops frame their objects: the box centre at the crop centre, the image
    scaled so that ``sqrt`` of the box area is ``object_size`` crop pixels; where the crop
    reaches outside the image it is zero.

    Args:
        box: ``[x1, y1, x2, y2]`` in the image's pixels (continuous coordinates: the
            image spans ``[0, w] x [0, h]``), overlapping the image.
    Returns:
        As :func:`letterbox`: (H, W, 3) float RGB in [0, 1], the scale, and the
        ``(x0, y0)`` offset (crop pixel = original pixel * scale + offset).
    Raises:
        EvalError: a malformed box, or one that does not overlap the image.
    """
    H, W = size
    x1, y1, x2, y2 = box = _check_box(box, "box")
    _check_overlap(box, image, "box_crop")
    scale = float(object_size) / math.sqrt((x2 - x1) * (y2 - y1))
    x0, y0 = W / 2 - scale * (x1 + x2) / 2, H / 2 - scale * (y1 + y2) / 2
    return place_image(image, scale, (x0, y0), size), scale, (x0, y0)


def read_boxes(path) -> dict[str, list[tuple[float, float, float, float]]]:
    """Object boxes for :func:`infer` from a file: CSV with a header naming the columns
    ``file,x1,y1,x2,y2`` (``.csv``), or JSON lines ``{"file": ..., "box": [x1, y1, x2,
    y2]}`` or ``{"file": ..., "boxes": [[x1, y1, x2, y2], ...]}`` (any other suffix; other
    fields are ignored, and an empty ``boxes`` says the image has no object, as
    ``nemopose detect`` writes). Boxes are in the image's pixels, upright as displayed.
    A relative ``file`` is taken from the boxes file's folder. Several boxes for one
    file are several objects in it, numbered 0, 1, ... in the file's order.

    Returns:
        ``{resolved image path: [(x1, y1, x2, y2), ...]}``, each image's boxes in order
        ([] for an image said to have none).
    Raises:
        EvalError: naming the file, the line and the field (a missing column, a
            malformed box, one box of an image given twice).
    """
    import csv
    import json

    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as err:
        raise EvalError(f"{path}: cannot read the boxes file ({err})") from err
    entries = []  # (line number, file, box or None: the file is listed without a box, the box's field)
    if path.suffix.lower() == ".csv":
        reader = csv.DictReader(text.splitlines())
        missing = [c for c in ("file", "x1", "y1", "x2", "y2") if c not in (reader.fieldnames or [])]
        if missing:
            raise EvalError(f"{path}: the header must name the columns file,x1,y1,x2,y2; missing {', '.join(missing)}")
        for row in reader:
            line = reader.line_num
            entries.append((line, row["file"], [row[c] for c in ("x1", "y1", "x2", "y2")], "columns x1,y1,x2,y2"))
    else:
        for line, raw in enumerate(text.splitlines(), start=1):
            if not raw.strip():
                continue
            try:
                obj = json.loads(raw)
            except json.JSONDecodeError as err:
                raise EvalError(f"{path} line {line}: not valid JSON ({err.msg})") from err
            if not isinstance(obj, dict) or "file" not in obj or ("box" in obj) == ("boxes" in obj):
                raise EvalError(f'{path} line {line}: expected an object with fields "file" and "box" (or "boxes")')
            if "box" in obj:
                entries.append((line, obj["file"], obj["box"], "field 'box'"))
            elif not isinstance(obj["boxes"], list):
                raise EvalError(
                    f"{path} line {line}: field 'boxes': expected a list of boxes [x1, y1, x2, y2]; "
                    f"got {obj['boxes']!r}"
                )
            else:
                entries.append((line, obj["file"], None, ""))
                entries += [(line, obj["file"], box, f"field 'boxes'[{k}]") for k, box in enumerate(obj["boxes"])]
    boxes, line_of = {}, {}
    for line, name, box, field in entries:
        if not isinstance(name, str) or not name.strip():
            raise EvalError(f"{path} line {line}: field 'file': expected an image path; got {name!r}")
        key = str((path.parent / name.strip()).resolve())
        if box is None:
            boxes.setdefault(key, [])
            continue
        values = _check_box(box, f"{path} line {line}: {field}")
        if (key, values) in line_of:  # a line pasted twice would solve one object twice
            raise EvalError(f"{path} line {line}: {name} has this box on line {line_of[key, values]} already")
        boxes.setdefault(key, []).append(values)
        line_of[key, values] = line
    if not boxes:
        raise EvalError(f"{path}: no boxes")
    return boxes


def _boxes_of(entry, where: str) -> list[tuple[float, float, float, float]]:
    """One image's boxes: ``entry`` is one box ``[x1, y1, x2, y2]``, or several (a list of
    boxes, or a detector's (K, 4) array or tensor; K may be 0). EvalError naming ``where``."""
    if isinstance(entry, torch.Tensor):
        entry = entry.detach().cpu().numpy()
    if isinstance(entry, np.ndarray) and entry.ndim == 2:
        several = list(entry)
    elif isinstance(entry, (list, tuple)) and all(
        isinstance(b, (list, tuple)) or (isinstance(b, (np.ndarray, torch.Tensor)) and b.ndim >= 1) for b in entry
    ):
        several = list(entry)  # also [] : no object in this image (a box of 0-d tensors is one box)
    else:
        return [_check_box(entry, where)]
    return [
        _check_box(b.tolist() if isinstance(b, (np.ndarray, torch.Tensor)) else b, f"{where}[{k}]")
        for k, b in enumerate(several)
    ]


def infer_items(files: Sequence[Path], boxes: dict | None) -> list[tuple[Path, int, tuple | None]]:
    """What :func:`infer` solves, in order: ``(file, object, box)`` per box of each file
    (``object`` numbers a file's boxes 0, 1, ...), or ``(file, 0, None)`` for a file
    without boxes (fitted whole). ``boxes``: ``{resolved path: [box, ...]}``."""
    items = []
    for path in files:
        listed = boxes.get(_key(path)) if boxes else None
        items += [(path, 0, None)] if listed is None else [(path, k, box) for k, box in enumerate(listed)]
    return items


def _check_overlap(box, image: np.ndarray, where: str) -> None:
    """EvalError naming ``where`` when ``box`` does not overlap the (h, w, 3) ``image``, or
    reaches further than the image's own size beyond one of its edges (such a box, e.g.
    +-1e9, frames nothing of the image)."""
    h, w = image.shape[:2]
    x1, y1, x2, y2 = box
    if x2 <= 0 or y2 <= 0 or x1 >= w or y1 >= h:
        raise EvalError(f"{where}: box {list(box)} does not overlap the {w} x {h} image")
    if x1 < -w or y1 < -h or x2 > 2 * w or y2 > 2 * h:
        raise EvalError(
            f"{where}: box {list(box)} reaches more than the image's size beyond the edges of the {w} x {h} image "
            f"(coordinates within [{-w}, {2 * w}] x [{-h}, {2 * h}])"
        )


# -- image files and overlay names ------------------------------------------------------------


def image_files(inputs) -> list[Path]:
    """The image files named by ``inputs`` (files, or folders: their ``IMAGE_SUFFIXES`` files), each once, in order."""
    inputs = [Path(p) for p in ([inputs] if isinstance(inputs, (str, Path)) else inputs)]
    files: dict[Path, Path] = {}  # resolved -> as given
    for p in inputs:
        if p.is_dir():
            entries = sorted(q for q in p.iterdir() if q.is_file())
            found = [q for q in entries if q.suffix.lower() in IMAGE_SUFFIXES]
            others = [q.name for q in entries if q.suffix.lower() not in IMAGE_SUFFIXES and not q.name.startswith(".")]
            if others:  # name them: a photo saved as .jfif or .heic would otherwise vanish unnoticed
                log.info(
                    "%s: left out %d files without an image suffix (%s): %s",
                    p,
                    len(others),
                    " ".join(IMAGE_SUFFIXES),
                    ", ".join(others[:5]) + (" ..." if len(others) > 5 else ""),
                )
        elif p.is_file():
            found = [p]
        else:
            raise EvalError(f"{p}: no such image file or folder")
        for q in found:
            files.setdefault(q.resolve(), q)
    if not files:
        raise EvalError(f"{', '.join(map(str, inputs))}: no images found ({', '.join(IMAGE_SUFFIXES)})")
    return list(files.values())


def _overlay_name(stem: str, taken: set[str], suffix: str = "_overlay.png") -> str:
    """``<stem><suffix>``, or ``<stem>-2<suffix>``, ``-3``, ... when that name is
    ``taken`` (files that share a stem, ``a/x.jpg`` and ``b/x.png``, must not overwrite
    each other's overlay); the name is added to ``taken``."""
    name, k = f"{stem}{suffix}", 1
    while name in taken:
        k += 1
        name = f"{stem}-{k}{suffix}"
    taken.add(name)
    return name


def _photo_camera(row: dict, object_size: float) -> PascalCamera:
    """A boxed row's pose as a camera in the original photo's pixels: the crop was the
    photo scaled by ``object_size / sqrt(box area)`` (:func:`box_crop`), so the viewport
    shrinks by that scale and the principal point is the row's ``centre``."""
    x1, y1, x2, y2 = row["box"]
    scale = object_size / math.sqrt((x2 - x1) * (y2 - y1))
    return row_camera(dict(row, principal=row["centre"]), row["focal"], row["viewport"] / scale)


def _read_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an image file, upright as a viewer shows it (EXIF orientation
    applied: phone photos are often stored sideways with an orientation tag)."""
    from PIL import Image, ImageOps, UnidentifiedImageError

    from ..data.format import rgb_array

    try:
        with Image.open(path) as im:
            return rgb_array(ImageOps.exif_transpose(im))
    except (UnidentifiedImageError, Image.DecompressionBombError, OSError, ValueError) as err:
        raise EvalError(f"{path}: not a readable image ({err})") from err


def _as_rgb(image, index: int) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an in-memory image: a PIL image (any mode, EXIF
    orientation applied) or a uint8 array (H, W), (H, W, 3) or (H, W, 4)."""
    from PIL import Image, ImageOps

    from ..data.format import rgb_array

    if isinstance(image, Image.Image):
        return rgb_array(ImageOps.exif_transpose(image))
    array = np.asarray(image) if isinstance(image, np.ndarray) else None
    shaped = array is not None and (array.ndim == 2 or (array.ndim == 3 and array.shape[2] in (3, 4)))
    if not shaped or array.dtype != np.uint8:
        got = f"an array of shape {array.shape} and dtype {array.dtype}" if array is not None else type(image).__name__
        raise EvalError(
            f"images[{index}]: expected a PIL image or a uint8 array (H, W), (H, W, 3) or (H, W, 4); got {got}"
        )
    if array.ndim == 2:
        return np.repeat(array[:, :, None], 3, axis=2)
    return np.ascontiguousarray(array[:, :, :3])


# -- solving -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Framing:
    """How plain images meet the model: the camera they are solved with (``focal``,
    ``viewport``) and, when some image has a box, the size a box is framed to
    (``object_size``: crop pixels that ``sqrt`` of its area becomes, :func:`box_crop`)."""

    focal: float
    viewport: float
    object_size: float | None = None

    @classmethod
    def of(cls, trained, focal=None, viewport=None, object_size=None, *, boxed: bool = False) -> Framing:
        """``focal`` / ``viewport`` as given, else the checkpoint's training camera, else
        PASCAL3D+'s; with ``boxed`` the ``object_size`` given, else the checkpoint's
        (EvalError when neither says)."""
        default_focal, default_viewport = trained.camera or (PASCAL3D_FOCAL, PASCAL3D_VIEWPORT)
        focal = default_focal if focal is None else float(focal)
        viewport = default_viewport if viewport is None else float(viewport)
        return cls(focal, viewport, _framing_size(trained, object_size) if boxed else None)


def _framing_size(trained, object_size) -> float:
    """The object size (crop pixels) to frame boxes to: ``object_size`` when given,
    else the checkpoint's; EvalError when neither says."""
    if object_size is not None:
        if not (float(object_size) > 0 and math.isfinite(float(object_size))):
            raise EvalError(f"object_size must be a positive number of crop pixels; got {object_size!r}")
        return float(object_size)
    if trained.object_size is None:
        raise EvalError(
            f"{trained.path} does not record its training crops' object size, so a box cannot be framed like them; "
            "give the object size in crop pixels (--object-size: sqrt of a typical training box's area)"
        )
    return trained.object_size


def _solve_rgb(trained, solver, rgb: list, framing: Framing, device, boxes=None):
    """Bring (H, W, 3) uint8 images into the model's crop and solve them in one batch:
    letterboxed whole, or (where ``boxes[b]`` is a box) framed by :func:`box_crop`.

    Returns ``(rows, crops, result)``: per image the fields of ``poses.jsonl`` but
    ``file`` and ``overlay``; the (B, H, W, 3) float crops; the solver's result."""
    H, W = trained.crop_size
    boxes = boxes if boxes is not None else [None] * len(rgb)
    crops, frames = [], []
    for image, box in zip(rgb, boxes):
        if box is None:
            crop, scale, offset = letterbox(image, (H, W))
        else:
            crop, scale, offset = box_crop(image, box, (H, W), framing.object_size)
        crops.append(crop)
        frames.append((scale, offset))
    images = torch.from_numpy(np.stack(crops)).permute(0, 3, 1, 2).float()
    with torch.no_grad():
        features = trained.extractor(images.to(device))
    windows = [image_window(image.shape[:2], scale, offset, (H, W)) for image, (scale, offset) in zip(rgb, frames)]
    features = features * _image_cells(windows, (H, W), features.shape[-2:]).to(features)
    result = solver.solve(features, torch.tensor([W / 2, H / 2]), framing.focal, framing.viewport, subtype=None)
    rows = []
    for (scale, (x0, y0)), rec, box in zip(frames, result.records(), boxes):
        px, py = rec["principal"]
        rows.append(
            dict(
                **rec,
                azimuth_deg=math.degrees(rec["azimuth"]),
                elevation_deg=math.degrees(rec["elevation"]),
                theta_deg=math.degrees(rec["theta"]),
                centre=[(px - x0) / scale, (py - y0) / scale],
                focal=framing.focal,
                viewport=framing.viewport,
                box=list(box) if box is not None else None,
            )
        )
    return rows, crops, result


def _image_cells(windows, size, cells) -> torch.Tensor:
    """(B, 1, h, w) float: 1 for the feature cells of which the image covers at least half,
    0 for those of the crop's zero padding (around a letterboxed photo, or beyond a photo's
    edge in a box's crop). The solver takes zero features as cells without evidence, so
    no object is found (its centre placed) where there is no image: without the mask a
    4000 x 10 photo, 0.16 pixels tall in the crop, had its object found in the padding,
    hundreds of pixels outside the photo."""
    H, W = size
    covered = torch.zeros(len(windows), 1, H, W)
    for b, (cx0, cy0, cx1, cy1) in enumerate(windows):
        covered[b, 0, cy0:cy1, cx0:cx1] = 1.0
    return (torch.nn.functional.adaptive_avg_pool2d(covered, tuple(cells)) >= 0.5).float()


def estimate_poses(
    model,
    images: Sequence,
    *,
    pose_config=None,
    focal: float | None = None,
    viewport: float | None = None,
    batch_size: int = 8,
    device: str = "auto",
    boxes: Sequence | None = None,
    object_size: float | None = None,
    trust_extractor: bool | str = False,
) -> list[dict]:
    """Poses of in-memory images (video frames, PIL images): :func:`infer` without files.

    Args:
        model: a run folder, checkpoint file or loaded
            :class:`~nemopose.engine.checkpoint.TrainedNeMo` (``device="auto"`` then
            solves where its weights are).
        images: PIL images (any mode; EXIF orientation applied) or uint8 arrays
            (H, W), (H, W, 3) RGB or (H, W, 4) RGBA, of any size: each is scaled to fit the
            model's crop as :func:`infer` does.
        pose_config: the solver's settings (default: ``PoseConfig(translation=True)``;
            a config of your own should keep ``translation=True`` unless the objects
            are centred in the crop).
        focal, viewport: the camera (None: the checkpoint's training camera).
        boxes: None, or one entry per image: None (letterboxed whole), the object's
            box ``[x1, y1, x2, y2]`` in that image's pixels, or several objects' boxes
            (a list of boxes, or a detector's (K, 4) array; K = 0: no object, no row),
            each framed as :func:`infer` frames boxes. A whole (N, 4) array is one box
            per image.
        object_size: the size to frame boxes to, in crop pixels (None: the checkpoint's).
        trust_extractor: as :func:`~nemopose.engine.checkpoint.load_for_inference` takes it.
    Returns:
        One dict per object (per image, in order; its boxes in order), with ``image``
        (the index into ``images``), ``object`` (the index among that image's boxes; 0
        without boxes) and the fields of ``infer``'s ``poses.jsonl`` except ``file`` and
        ``overlay`` (``docs/outputs.md``): angles in radians and ``*_deg``,
        ``distance``, ``subtype``, ``loss``, ``principal`` (crop pixels), ``centre`` (the
        object centre in the image's own pixels), ``focal``, ``viewport``, ``box``.
    Raises:
        EvalError: an image that is neither, or a malformed box, naming its index.
    """
    from ..pose import PoseConfig

    rgb = [_as_rgb(image, k) for k, image in enumerate(images)]  # every image checked before any is solved
    entries = [None] * len(rgb) if boxes is None else list(boxes)  # a list, or a detector's (N, 4) array or tensor
    if len(entries) != len(rgb):
        raise EvalError(f"boxes: expected one entry per image ({len(rgb)}); got {len(entries)}")
    items = []  # (image index, object, box)
    for k, entry in enumerate(entries):
        listed = [None] if entry is None else _boxes_of(entry, f"boxes[{k}]")
        for j, box in enumerate(listed):
            if box is not None:
                _check_overlap(box, rgb[k], f"boxes[{k}]" + (f"[{j}]" if len(listed) > 1 else ""))
            items.append((k, j, box))
    trained, dev = load_model(model, device, trust_extractor)
    framing = Framing.of(trained, focal, viewport, object_size, boxed=any(box is not None for *_, box in items))
    solver = build_solver(trained, pose_config or PoseConfig(translation=True), dev)
    rows = []
    for start in range(0, len(items), batch_size):
        part = items[start : start + batch_size]
        solved = _solve_rgb(trained, solver, [rgb[k] for k, _, _ in part], framing, dev, [box for *_, box in part])[0]
        rows.extend(dict(image=k, object=j, **row) for (k, j, _), row in zip(part, solved))
    return rows


# -- infer: plain image files into a folder -----------------------------------------------------


class InferRows(list):
    """What :func:`infer` returns: its rows (dicts as in ``poses.jsonl``, in input order),
    with what the command line reports about them.

    Attributes:
        earlier: per row, whether an earlier run into the folder solved it (this one read
            it back from ``poses.jsonl``).
        objects: the objects asked for (one per input file, or per box of it); those
            without a row were skipped (an unreadable file, a box that misses its image).
        files: the input image files.
        by_object: whether rows are told apart by their ``object`` (some file has other
            than one object).
        boxed: whether the objects had boxes (given, or found by ``detect``).
    """

    def __init__(self, rows, *, earlier: Sequence[bool], objects: int, files: int, by_object: bool, boxed: bool):
        super().__init__(rows)
        self.earlier, self.objects, self.files = list(earlier), objects, files
        self.by_object, self.boxed = by_object, boxed


def infer(
    checkpoint,
    inputs,
    out_dir,
    *,
    pose_config=None,
    focal: float | None = None,
    viewport: float | None = None,
    batch_size: int = 8,
    device: str = "auto",
    overlays: bool = True,
    progress: bool = False,
    boxes=None,
    object_size: float | None = None,
    detect: bool = False,
    coco_classes: Sequence[str] | None = None,
    trust_extractor: bool | str = False,
) -> InferRows:
    """Poses of plain images (files, or folders of JPEG/PNG/BMP/TIFF/WebP) of the model's category.

    Returns one row per object, in input order, as in ``<out_dir>/poses.jsonl``: per
    readable input file, or per box of it when ``boxes`` gives it several. Fields:
    ``file`` (as given), ``object`` (the box's index among its file's boxes; 0 for a
    file with one box or none), ``azimuth``, ``elevation``, ``theta`` (radians) and ``*_deg``,
    ``distance``, ``subtype``, ``loss``, ``principal`` (crop pixels), ``centre`` (the
    object centre in the original image's pixels, upright as displayed), ``focal`` and
    ``viewport`` (the camera used), ``box`` (or None) and ``overlay`` (its file name, or None).
    The list is an :class:`InferRows`: it also tells which rows an earlier run solved.

    A file that is not a readable image (truncated, or not an image at all) is skipped
    with a warning naming it, and gets no row, so a rerun tries it again; when no input
    is readable, EvalError.

    Resumable: rows are appended per finished batch, and a rerun into the same
    ``out_dir`` solves only the objects that have no row yet; ``out_dir/infer-settings.json``
    refuses a rerun with other settings (model, camera, solver).

    ``focal`` / ``viewport``: None takes the training camera stored in the checkpoint,
    or PASCAL3D+'s (1, 3000) when the checkpoint has none.

    ``pose_config``: None is ``PoseConfig(translation=True)``, as on the command line; a
    config of your own should keep ``translation=True`` (``PoseConfig()`` has it off),
    since nothing says where in a plain image the object is.

    ``boxes``: a file for :func:`read_boxes` or a mapping ``{image file: box or list of
    boxes}`` (``[x1, y1, x2, y2]`` in image pixels, upright as displayed; a detector's (K, 4)
    array; an empty list gives the image no row). Each box is framed by :func:`box_crop` to
    ``object_size`` crop pixels (None: the checkpoint's) and solved on its own; an image
    without boxes is letterboxed whole; a box outside its image is skipped like an
    unreadable file; boxes of files not among the inputs are reported. Overlays:
    ``<stem>_obj<k>_overlay.png`` per box of an image with several, and ``<stem>_poses.png``
    with every object's mesh (the rows' ``photo_overlay``).

    ``detect``: find the boxes first, with :func:`~nemopose.eval.detect.detect_boxes`'s
    default detector for the model's category (or ``coco_classes``), into
    ``out_dir/detections.jsonl`` (kept: a rerun detects only the images it lacks).
    ``trust_extractor``: as :func:`~nemopose.engine.checkpoint.load_for_inference` takes it.
    """
    from ..pose import PoseConfig

    if detect and boxes is not None:
        raise EvalError("detect finds the boxes that boxes gives; give one of them")
    files = image_files(inputs)
    boxes = _boxes_by_file(boxes) if boxes is not None else None
    trained, dev = load_model(checkpoint, device, trust_extractor)
    out_dir = Path(out_dir)
    with lock_out_dir(out_dir, "nemopose infer"):  # one writer per folder, for the whole run
        if detect:
            boxes = _detect(files, out_dir, trained, dev, coco_classes, progress)
        framing = Framing.of(trained, focal, viewport, object_size, boxed=bool(boxes))
        out_dir.mkdir(parents=True, exist_ok=True)
        solver = build_solver(trained, pose_config or PoseConfig(translation=True), dev)
        _check_infer_settings(out_dir, trained, solver, framing, overlays, boxed=bool(boxes))
        _report_boxes(boxes, files)
        plan = _ResumePlan.of(out_dir / "poses.jsonl", files, boxes)
        names = _OverlayNames(plan.done.values())
        run = _PhotoRun(trained, solver, framing, dev, out_dir, overlays)
        touched = run.solve(plan, names, batch_size, progress)
        run.draw_photos(plan, names, touched, files)
        return plan.finished(files, boxed=bool(boxes))


def _detect(files: Sequence[Path], out_dir: Path, trained, device, coco_classes, progress: bool) -> dict:
    """``infer(detect=True)``'s boxes: :func:`~nemopose.eval.detect.detect_boxes` for the
    model's category, into ``out_dir/detections.jsonl``."""
    from .detect import detect_boxes

    return detect_boxes(
        files,
        out_dir / "detections.jsonl",
        trained.category,
        coco_classes=coco_classes,
        device=device,
        progress=progress,
    )


def _boxes_by_file(boxes) -> dict[str, list[tuple[float, float, float, float]]]:
    """``infer``'s ``boxes`` as ``{resolved image path: [box, ...]}``: a boxes file
    (:func:`read_boxes`), or a mapping of image files to a box or a list of boxes."""
    if not isinstance(boxes, dict):
        return read_boxes(boxes)
    by_file = {}
    for f, b in boxes.items():
        if _key(f) in by_file:
            raise EvalError(
                f"boxes: {str(f)!r} names a file given already under another name; give each file once, "
                "with a list of its boxes"
            )
        by_file[_key(f)] = _boxes_of(b, f"boxes[{str(f)!r}]")
    return by_file


def _report_boxes(boxes: dict | None, files: Sequence[Path]) -> None:
    """Say how the boxes (if any) meet the inputs: EvalError when no input has one (a path
    taken from the wrong folder); a warning for boxes of files that are not inputs."""
    if not boxes:
        return
    inputs_known = {_key(path) for path in files}
    unmatched = [f for f in boxes if f not in inputs_known]
    if len(unmatched) == len(boxes):
        raise EvalError(
            f"none of the {len(boxes)} files that have boxes is one of the input images (first box: {unmatched[0]}; "
            f"first input: {_key(files[0])}); a relative path in a boxes file is taken from that file's folder"
        )
    if unmatched:
        log.warning(
            "%d of the %d files that have boxes are not among the inputs (first: %s)",
            len(unmatched),
            len(boxes),
            unmatched[0],
        )
    without = sum(_key(path) not in boxes for path in files)
    if without:
        log.info("%d of the %d images have no box: they are fitted into the crop whole", without, len(files))
    empty = sum(boxes.get(_key(path)) == [] for path in files)
    if empty:
        log.info("%d of the %d images have an empty list of boxes: they get no pose", empty, len(files))


def _check_infer_settings(out_dir: Path, trained, solver, framing: Framing, overlays: bool, *, boxed: bool) -> None:
    """Refuse a rerun into ``out_dir`` with other settings than ``infer-settings.json``'s
    (written by the first run): the model, the camera, the solver, the overlays."""
    from ..engine.checkpoint import weights_sha256

    settings = dict(
        checkpoint=str(trained.path),
        checkpoint_step=trained.step,
        category=trained.category,
        mesh_type=trained.mesh_type,
        pose=pose_settings_json(solver),
        clutter_centers=solver.config.clutter_centers,
        focal=framing.focal,
        viewport=framing.viewport,
        overlays=overlays,
        # a retrained run at the same step differs
        weights_sha256=weights_sha256(trained.extractor, trained.mesh_model),
    )
    if boxed:  # recorded only when given, so a folder made without boxes resumes without
        settings.update(object_size=framing.object_size)
    poses_file, settings_file = out_dir / "poses.jsonl", out_dir / "infer-settings.json"
    in_use = poses_file.is_file() and poses_file.stat().st_size > 0
    if in_use and not settings_file.is_file():
        raise EvalError(
            f"{poses_file} holds poses but {settings_file} is missing, so what made them is unknown; "
            "use another --out, or delete poses.jsonl to solve them again"
        )
    # the boxes are no setting: each finished row is checked against its box (a boxes file may
    # grow between runs, as a resumed `detect` makes it)
    check_settings_file(settings_file, settings, cosmetic=("checkpoint",), in_use=in_use)


@dataclass
class _ResumePlan:
    """What one infer call solves: every object ``(file, object, box)`` of the inputs in
    order (``items``), the rows on file by ``(resolved file, object)`` (``done``; grows as
    objects are solved) and the objects without one (``todo``)."""

    poses_file: Path
    items: list
    several: set  # resolved files with several objects: named "<file> object <k>" in messages
    done: dict
    todo: list
    earlier: set  # the keys of ``done`` before this run

    @classmethod
    def of(cls, poses_file: Path, files: Sequence[Path], boxes: dict | None) -> _ResumePlan:
        """The plan for ``files`` (and ``boxes``) into a folder whose ``poses_file`` holds
        earlier rows; EvalError when one of them was solved with another box."""
        items = infer_items(files, boxes)
        several = {_key(path) for path in files if boxes and len(boxes.get(_key(path)) or ()) > 1}
        done = {(_key(row["file"]), row.get("object", 0)): row for row in read_predictions(poses_file, key="file")}
        plan = cls(poses_file, items, several, done, [], set(done))
        for path, obj, box in items:
            row = done.get((_key(path), obj))
            if row is not None and row.get("box") != (list(box) if box is not None else None):
                now = list(box) if box is not None else None
                raise EvalError(
                    f"{poses_file}: {plan.label(path, obj)} was solved with box {row.get('box')} there, {now} now; "
                    "use another --out, or delete its line to solve it again"
                )
        plan.todo = [(path, obj, box) for path, obj, box in items if (_key(path), obj) not in done]
        if len(plan.todo) < len(items):
            log.info(
                "%s holds the poses of %d of these %d %s already; solving the other %d",
                poses_file,
                len(items) - len(plan.todo),
                len(items),
                "objects" if several else "images",
                len(plan.todo),
            )
        return plan

    def label(self, path: Path, obj: int) -> str:
        """How messages name an object: its file, and its number in a file of several."""
        return f"{path} object {obj}" if _key(path) in self.several else str(path)

    def finished(self, files: Sequence[Path], *, boxed: bool) -> InferRows:
        """The rows of the objects that have one, in input order, after saying which have
        none (a warning; EvalError when none has)."""
        missing = [(path, obj) for path, obj, _ in self.items if (_key(path), obj) not in self.done]
        if missing:
            what = "readable images" + (" (or their box misses them)" if boxed else "")
            noun = "objects" if self.several or len(self.items) != len(files) else "files"
            if len(missing) == len(self.items):
                raise EvalError(
                    f"none of the {len(self.items)} input {noun} got a pose: they are not {what} (first: "
                    f"{self.label(*missing[0])})"
                )
            listed = ", ".join(self.label(*m) for m in missing[:5])
            listed += f" and {len(missing) - 5} more" if len(missing) > 5 else ""
            log.warning(
                "%d of the %d %s are not %s and have no pose: %s", len(missing), len(self.items), noun, what, listed
            )
        keys = [(_key(path), obj) for path, obj, _ in self.items if (_key(path), obj) in self.done]
        by_object = len(self.items) != len(files) or any(obj for _, obj, _ in self.items)
        return InferRows(
            [self.done[k] for k in keys],
            earlier=[k in self.earlier for k in keys],
            objects=len(self.items),
            files=len(files),
            by_object=by_object,
            boxed=boxed,
        )


class _OverlayNames:
    """The overlay files' names in an infer folder, each used once: ``crop[file, object]``
    (the crop with the mesh) and ``photo[resolved file]`` (a boxed photo with all its
    objects, named by each of its rows); those of earlier rows are taken already."""

    def __init__(self, rows_on_file):
        rows = list(rows_on_file)
        self.taken = {row["overlay"] for row in rows if row.get("overlay")}
        self.photo = {_key(row["file"]): row["photo_overlay"] for row in rows if row.get("photo_overlay")}
        self.taken |= set(self.photo.values())
        self.crop = {}  # given as files are read: an unreadable file takes none

    def name(self, plan: _ResumePlan, path: Path, obj: int, boxed: bool, photos: bool) -> None:
        """Name the overlays of an object about to be solved (``photos``: also its photo's)."""
        stem = f"{path.stem}_obj{obj}" if _key(path) in plan.several else path.stem
        self.crop[path, obj] = _overlay_name(stem, self.taken)
        if boxed and photos and _key(path) not in self.photo:
            self.photo[_key(path)] = _overlay_name(path.stem, self.taken, "_poses.png")


@dataclass(frozen=True)
class _PhotoRun:
    """The model, solver, framing and output folder of one infer call."""

    trained: object
    solver: object
    framing: Framing
    device: object
    out_dir: Path
    overlays: bool

    def solve(self, plan: _ResumePlan, names: _OverlayNames, batch_size: int, progress: bool) -> set[str]:
        """Solve ``plan.todo`` in batches of ``batch_size`` objects, appending each batch's
        rows to ``poses.jsonl`` after its overlays; returns the boxed files of which an
        object was solved (their photo overlays are to be drawn again)."""
        bar = None
        if progress and plan.todo:
            from tqdm import tqdm

            bar = tqdm(total=len(plan.todo), desc="infer", unit="obj" if plan.several else "img")
        unreadable, touched = set(), set()  # unreadable files: all their objects are skipped, warned of once
        for start in range(0, len(plan.todo), batch_size):
            batch = plan.todo[start : start + batch_size]
            rgb, part = self._read(batch, plan, names, unreadable)
            if bar is not None:
                bar.update(len(batch) - len(part))
            if not part:
                continue
            rows = self._solve_batch(rgb, part, names)
            # the overlays exist before their rows: a row on file means that object is finished
            append_rows(plan.poses_file, rows)
            plan.done.update(((_key(row["file"]), row["object"]), row) for row in rows)
            touched.update(_key(row["file"]) for row in rows if row["photo_overlay"])
            if bar is not None:
                bar.update(len(part))
        if bar is not None:
            bar.close()
        return touched

    def _read(self, batch: list, plan: _ResumePlan, names: _OverlayNames, unreadable: set) -> tuple[list, list]:
        """The images of a batch's objects, each file read once, and the objects to solve:
        those of readable files whose box overlaps their image (the others are skipped
        with a warning); names their overlays."""
        rgb, part, read = [], [], {}
        for path, obj, box in batch:
            if path in unreadable:
                continue
            if path not in read:
                try:
                    read[path] = _read_rgb(path)
                except EvalError as err:
                    log.warning("skipped %s", err)
                    unreadable.add(path)
                    continue
            if box is not None:
                try:
                    _check_overlap(box, read[path], plan.label(path, obj))
                except EvalError as err:
                    log.warning("skipped %s", err)
                    continue
            rgb.append(read[path])
            part.append((path, obj, box))
            names.name(plan, path, obj, boxed=box is not None, photos=self.overlays)
        return rgb, part

    def _solve_batch(self, rgb: list, part: list, names: _OverlayNames) -> list[dict]:
        """The rows of one batch's objects ``part`` (images ``rgb``), their crop overlays saved."""
        boxes = [box for *_, box in part]
        solved, crops, result = _solve_rgb(self.trained, self.solver, rgb, self.framing, self.device, boxes)
        rows = []
        for b, ((path, obj, _), rec) in enumerate(zip(part, solved)):
            row = dict(
                file=str(path),
                object=obj,
                **rec,
                overlay=names.crop[path, obj] if self.overlays else None,
                photo_overlay=names.photo.get(_key(path)) if self.overlays and rec["box"] is not None else None,
            )
            if self.overlays:
                mesh = self.trained.meshes[rec["subtype"]]
                overlay = mesh_overlay(crops[b], mesh, row_camera(rec, self.framing.focal, self.framing.viewport))
                occ = occluder_image(
                    result.silhouette[b].numpy(), result.occluder[b].numpy(), tuple(self.trained.crop_size)
                )
                save_png(self.out_dir / names.crop[path, obj], np.concatenate([overlay, occ], axis=1))
            rows.append(row)
        return rows

    def draw_photos(self, plan: _ResumePlan, names: _OverlayNames, touched: set, files: Sequence[Path]) -> None:
        """The whole-photo overlays of boxed files (after the batches: a photo's objects may
        span several): of those with an object solved now, and of those whose file is missing."""
        objects_of: dict[Path, list[int]] = {}  # each file's object numbers, in order (one pass, not one per photo)
        for path, obj, _ in plan.items:
            objects_of.setdefault(path, []).append(obj)
        for path in files:
            name = names.photo.get(_key(path))
            if name is None or not (_key(path) in touched or not (self.out_dir / name).is_file()):
                continue
            solved = [plan.done.get((_key(path), obj)) for obj in objects_of.get(path, [])]
            solved = [row for row in solved if row is not None and row.get("box") is not None]
            if solved:
                size = self.framing.object_size
                meshes = self.trained.meshes
                objects = [(meshes[row["subtype"]], _photo_camera(row, size), row["box"]) for row in solved]
                save_png(self.out_dir / name, photo_overlay(_read_rgb(path), objects))
