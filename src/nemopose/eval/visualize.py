"""``nemopose visualize`` and ``nemopose infer``: figure panels for dataset images, and
poses with overlays for plain images.

``visualize`` runs the solver on chosen images of a prepared split and writes, per
image, the paper's four panels (``figures.py``): input, mesh at the prediction,
occluder localisation and the loss landscape around the ground truth.

``infer`` takes plain images (JPEG, PNG, ...) of a trained category. Each image is scaled to fit
the model's crop (aspect kept, zero padding), the principal point is put at the crop
centre and the object centre is optimised too (``translation``), since nothing says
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
object's box (``boxes``: from a detector or drawn by hand), the crop is instead cut
around it to frame the object about as the training crops do (:func:`box_crop`): the
box centre at the crop centre, scaled so that ``sqrt`` of the box area is the training
crops' median object size (the checkpoint's ``object_size``). The training crops are
centred on the principal point and scaled by the distance, so this is an approximation;
the solved object centre (``translation``) takes up the difference.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from ..geometry import PASCAL3D_FOCAL, PASCAL3D_VIEWPORT, PascalCamera
from .evaluate import EvalError, build_solver
from .figures import loss_landscapes, mesh_overlay, occluder_image, photo_overlay, predicted_offsets_deg, save_panels, save_png

log = logging.getLogger(__name__)

__all__ = ["visualize", "infer", "estimate_poses", "IMAGE_SUFFIXES", "letterbox", "box_crop", "read_boxes", "infer_items"]

#: the files ``infer`` takes from a folder (a file named on its own may be any format Pillow reads)
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")


def _load_model(checkpoint, device):
    from ..engine.checkpoint import TrainedNeMo, load_for_inference
    from ..engine.distributed import resolve_device

    if isinstance(checkpoint, TrainedNeMo) and device == "auto":
        # a loaded model is solved where its weights are
        weights = next(iter(checkpoint.extractor.parameters()), None) if hasattr(checkpoint.extractor, "parameters") else None
        return checkpoint, weights.device if weights is not None else torch.device("cpu")
    dev = resolve_device(device) if isinstance(device, str) else torch.device(device)
    trained = checkpoint if isinstance(checkpoint, TrainedNeMo) else load_for_inference(checkpoint, dev)
    return trained, dev


def _camera(row: dict, focal, viewport) -> PascalCamera:
    f64 = lambda v: torch.tensor([float(v)], dtype=torch.float64)  # noqa: E731
    return PascalCamera(
        f64(row["azimuth"]), f64(row["elevation"]), f64(row["theta"]), f64(row["distance"]),
        torch.tensor([row["principal"]], dtype=torch.float64), f64(focal), f64(viewport),
    )


def visualize(
    checkpoint,
    data_root,
    split: str,
    out_dir,
    *,
    ids: Sequence[str] | None = None,
    count: int = 4,
    pose_config=None,
    subtype: str = "given",
    clutter_centers: int = 1,
    landscape: bool = True,
    step_deg: float = 5.0,
    device: str = "auto",
    progress: bool = False,
) -> list[Path]:
    """Figure panels for images of a prepared split (``ids``, or the first ``count``;
    all of them, with a note in the log, when the split has fewer).

    Returns the paths written: per image ``<split>-<id>.png`` (2 x 2 figure) and its
    panels ``<split>-<id>_input.png``, ``_mesh.png``, ``_occluder.png``.
    """
    from ..data import PreparedDataset
    from ..pose import PoseConfig

    pose_config = pose_config or PoseConfig()
    trained, dev = _load_model(checkpoint, device)
    solver = build_solver(trained, pose_config, dev, clutter_centers)
    dataset = PreparedDataset(data_root, trained.category, split, mesh_type=None)
    index = {r.id: n for n, r in enumerate(dataset.records)}
    if ids:
        missing = [i for i in ids if i not in index]
        if missing:
            raise EvalError(f"{dataset.records_file}: no record with id {missing[0]!r} (field 'id')")
        rows = [index[i] for i in ids]
    else:
        rows = list(range(min(count, len(dataset))))
        if count > len(dataset):
            log.info("%s holds %d images; drawing all of them", dataset.records_file, len(dataset))
    paths = []
    if progress:
        from tqdm import tqdm

        rows = tqdm(rows, desc=f"visualize {split}", unit="img")
    for n in rows:
        sample = dataset[n]
        with torch.no_grad():
            features = trained.extractor(sample["image"][None].to(dev))
        gt_sub = 0 if trained.mesh_type == "single_cuboid" or len(trained.meshes) == 1 else sample["cad_index"] - 1
        result = solver.solve(
            features, sample["principal"], sample["focal"], sample["viewport"],
            subtype=torch.tensor([gt_sub]) if subtype == "given" else None,
        )
        pred = result.records()[0]
        image = sample["image"].permute(1, 2, 0).numpy().astype(np.float64)
        overlay = mesh_overlay(image, trained.meshes[pred["subtype"]], _camera(pred, sample["focal"], sample["viewport"]))
        occ = occluder_image(result.silhouette[0].numpy(), result.occluder[0].numpy(), image.shape[:2])
        gt = dict(azimuth=sample["azimuth"], elevation=sample["elevation"], theta=sample["theta"])
        scapes = None
        if landscape:
            gt_row = dict(gt, distance=sample["distance"], principal=sample["principal"].tolist())
            scapes = loss_landscapes(
                solver, features[0], _camera(gt_row, sample["focal"], sample["viewport"]), gt_sub, step_deg=step_deg
            )
        error = math.degrees(float(_error(pred, gt)))
        title = f"{trained.category} {split} {sample['id']}: error {error:.1f} deg, loss {pred['loss']:.3f}"
        # the split in the name: test and test_L1..L3 share their image ids
        stem = f"{split}-{sample['id']}".replace("/", "_")
        paths += save_panels(out_dir, stem, image, overlay, occ, scapes, predicted_offsets_deg(pred, gt), title)
    return paths


def _error(pred: dict, gt: dict) -> torch.Tensor:
    from .metrics import pose_errors

    return pose_errors(([pred["azimuth"]], [pred["elevation"]], [pred["theta"]]), ([gt["azimuth"]], [gt["elevation"]], [gt["theta"]]))[0]


def letterbox(image: np.ndarray, size: tuple[int, int]):
    """Scale an (h, w, 3) uint8 image to fit (H, W), aspect kept, centred, zero-padded.

    Returns:
        (H, W, 3) float RGB in [0, 1], the scale, and the ``(x0, y0)`` offset of the
        scaled image in the crop (crop pixel = original pixel * scale + offset).
    """
    from PIL import Image

    H, W = size
    h, w = image.shape[:2]
    scale = min(H / h, W / w)
    nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
    resized = np.asarray(Image.fromarray(image).resize((nw, nh), Image.Resampling.BILINEAR))
    out = np.zeros((H, W, 3), dtype=np.float64)
    y0, x0 = (H - nh) // 2, (W - nw) // 2
    out[y0 : y0 + nh, x0 : x0 + nw] = resized / 255.0
    return out, scale, (x0, y0)


def _check_box(box, where: str) -> tuple[float, float, float, float]:
    """``box`` as four floats ``x1 < x2``, ``y1 < y2``; EvalError naming ``where`` if not."""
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
    from PIL import Image

    H, W = size
    h, w = image.shape[:2]
    x1, y1, x2, y2 = box = _check_box(box, "box")
    _check_overlap(box, image, "box_crop")
    scale = float(object_size) / math.sqrt((x2 - x1) * (y2 - y1))
    x0, y0 = W / 2 - scale * (x1 + x2) / 2, H / 2 - scale * (y1 + y2) / 2
    out = np.zeros((H, W, 3), dtype=np.float64)
    # the crop pixels the image covers, whole pixels (an edge within rounding of a pixel edge
    # counts as on it); the source box is mapped back from them exactly
    eps = 1e-6
    cx0, cy0 = max(0, math.ceil(x0 - eps)), max(0, math.ceil(y0 - eps))
    cx1, cy1 = min(W, math.floor(x0 + w * scale + eps)), min(H, math.floor(y0 + h * scale + eps))
    if cx1 > cx0 and cy1 > cy0:
        source = (
            max(0.0, (cx0 - x0) / scale), max(0.0, (cy0 - y0) / scale),
            min(float(w), (cx1 - x0) / scale), min(float(h), (cy1 - y0) / scale),
        )  # fmt: skip
        resized = Image.fromarray(image).resize((cx1 - cx0, cy1 - cy0), Image.Resampling.BILINEAR, box=source, reducing_gap=2.0)
        out[cy0:cy1, cx0:cx1] = np.asarray(resized) / 255.0
    return out, scale, (x0, y0)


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
                raise EvalError(f"{path} line {line}: field 'boxes': expected a list of boxes [x1, y1, x2, y2]; got {obj['boxes']!r}")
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
    return [_check_box(b.tolist() if isinstance(b, (np.ndarray, torch.Tensor)) else b, f"{where}[{k}]") for k, b in enumerate(several)]


def infer_items(files: Sequence[Path], boxes: dict | None) -> list[tuple[Path, int, tuple | None]]:
    """What :func:`infer` solves, in order: ``(file, object, box)`` per box of each file
    (``object`` numbers a file's boxes 0, 1, ...), or ``(file, 0, None)`` for a file
    without boxes (fitted whole). ``boxes``: ``{resolved path: [box, ...]}``."""
    items = []
    for path in files:
        listed = boxes.get(str(Path(path).resolve())) if boxes else None
        items += [(path, 0, None)] if listed is None else [(path, k, box) for k, box in enumerate(listed)]
    return items


def _check_overlap(box, image: np.ndarray, where: str) -> None:
    """EvalError naming ``where`` when ``box`` does not overlap the (h, w, 3) ``image``."""
    h, w = image.shape[:2]
    x1, y1, x2, y2 = box
    if x2 <= 0 or y2 <= 0 or x1 >= w or y1 >= h:
        raise EvalError(f"{where}: box {list(box)} does not overlap the {w} x {h} image")


def _framing_size(trained, object_size) -> float:
    """The object size (crop pixels) to frame boxes to: ``object_size`` when given,
    else the checkpoint's; EvalError when neither says."""
    if object_size is not None:
        if not (float(object_size) > 0 and math.isfinite(float(object_size))):
            raise EvalError(f"object_size must be a positive number of crop pixels; got {object_size!r}")
        return float(object_size)
    if trained.object_size is None:
        raise EvalError(
            f"{trained.path} does not record its training crops' object size (made by an older nemopose), so a box "
            "cannot be framed like them; give the object size in crop pixels (--object-size: sqrt of a typical "
            "training box's area), or retrain"
        )
    return trained.object_size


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
                log.info("%s: left out %d files without an image suffix (%s): %s", p, len(others), " ".join(IMAGE_SUFFIXES),
                         ", ".join(others[:5]) + (" ..." if len(others) > 5 else ""))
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
    return _camera(dict(row, principal=row["centre"]), row["focal"], row["viewport"] / scale)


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
    if array is None or array.dtype != np.uint8 or not (array.ndim == 2 or (array.ndim == 3 and array.shape[2] in (3, 4))):
        got = f"an array of shape {array.shape} and dtype {array.dtype}" if array is not None else type(image).__name__
        raise EvalError(f"images[{index}]: expected a PIL image or a uint8 array (H, W), (H, W, 3) or (H, W, 4); got {got}")
    if array.ndim == 2:
        return np.repeat(array[:, :, None], 3, axis=2)
    return np.ascontiguousarray(array[:, :, :3])


def _inference_camera(trained, focal, viewport) -> tuple[float, float]:
    """The ``(focal, viewport)`` to solve with: those given, else the checkpoint's training
    camera, else PASCAL3D+'s."""
    default_focal, default_viewport = trained.camera or (PASCAL3D_FOCAL, PASCAL3D_VIEWPORT)
    return (default_focal if focal is None else float(focal), default_viewport if viewport is None else float(viewport))


def _solve_rgb(trained, solver, rgb: list, focal: float, viewport: float, device, boxes=None, object_size=None):
    """Bring (H, W, 3) uint8 images into the model's crop and solve them in one batch:
    letterboxed whole, or (where ``boxes[b]`` is a box) framed by :func:`box_crop` to
    ``object_size`` crop pixels.

    Returns ``(rows, crops, result)``: per image the fields of ``poses.jsonl`` but
    ``file`` and ``overlay``; the (B, H, W, 3) float crops; the solver's result."""
    H, W = trained.crop_size
    boxes = boxes if boxes is not None else [None] * len(rgb)
    crops, frames = [], []
    for image, box in zip(rgb, boxes):
        if box is None:
            crop, scale, offset = letterbox(image, (H, W))
        else:
            crop, scale, offset = box_crop(image, box, (H, W), object_size)
        crops.append(crop)
        frames.append((scale, offset))
    images = torch.from_numpy(np.stack(crops)).permute(0, 3, 1, 2).float()
    with torch.no_grad():
        features = trained.extractor(images.to(device))
    result = solver.solve(features, torch.tensor([W / 2, H / 2]), focal, viewport, subtype=None)
    rows = []
    for (scale, (x0, y0)), rec, box in zip(frames, result.records(), boxes):
        px, py = rec["principal"]
        rows.append(dict(
            **rec,
            azimuth_deg=math.degrees(rec["azimuth"]),
            elevation_deg=math.degrees(rec["elevation"]),
            theta_deg=math.degrees(rec["theta"]),
            centre=[(px - x0) / scale, (py - y0) / scale],
            focal=focal,
            viewport=viewport,
            box=list(box) if box is not None else None,
        ))
    return rows, crops, result


def estimate_poses(
    model,
    images: Sequence,
    *,
    pose_config=None,
    clutter_centers: int = 1,
    focal: float | None = None,
    viewport: float | None = None,
    batch_size: int = 8,
    device: str = "auto",
    boxes: Sequence | None = None,
    object_size: float | None = None,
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
    trained, dev = _load_model(model, device)
    size = _framing_size(trained, object_size) if any(box is not None for *_, box in items) else None
    focal, viewport = _inference_camera(trained, focal, viewport)
    solver = build_solver(trained, pose_config or PoseConfig(translation=True), dev, clutter_centers)
    rows = []
    for start in range(0, len(items), batch_size):
        part = items[start : start + batch_size]
        solved = _solve_rgb(trained, solver, [rgb[k] for k, _, _ in part], focal, viewport, dev, [box for *_, box in part], size)[0]
        rows.extend(dict(image=k, object=j, **row) for (k, j, _), row in zip(part, solved))
    return rows


def infer(
    checkpoint,
    inputs,
    out_dir,
    *,
    pose_config=None,
    clutter_centers: int = 1,
    focal: float | None = None,
    viewport: float | None = None,
    batch_size: int = 8,
    device: str = "auto",
    overlays: bool = True,
    progress: bool = False,
    boxes=None,
    object_size: float | None = None,
) -> list[dict]:
    """Poses of plain images (files, or folders of JPEG/PNG/BMP/TIFF/WebP) of the model's category.

    Returns one row per object, in input order, as in ``<out_dir>/poses.jsonl``: per
    readable input file, or per box of it when ``boxes`` gives it several. Fields:
    ``file`` (as given), ``object`` (the box's index among its file's boxes; 0 for a
    file with one box or none), ``azimuth``, ``elevation``, ``theta`` (radians) and ``*_deg``,
    ``distance``, ``subtype``, ``loss``, ``principal`` (crop pixels), ``centre`` (the
    object centre in the original image's pixels, upright as displayed), ``focal`` and
    ``viewport`` (the camera used), ``box`` (or None) and ``overlay`` (its file name, or None).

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

    ``boxes``: the objects' boxes, as a file for :func:`read_boxes` or a mapping ``{image
    file: box or list of boxes}`` (a box is ``[x1, y1, x2, y2]`` in image pixels, upright
    as displayed; a list may be a detector's (K, 4) array, and an empty one gives that
    image no row). Each box is framed by :func:`box_crop` to ``object_size`` crop pixels
    (None: the checkpoint's) and solved on its own; an image without boxes is
    letterboxed whole. A box that does not overlap its image is skipped like an
    unreadable file; boxes of files that are not among the inputs are reported. The
    overlay of an image's box ``k`` is ``<stem>_obj<k>_overlay.png`` when it has several,
    and the whole photo with every object's mesh is ``<stem>_poses.png`` (the rows'
    ``photo_overlay``; :func:`~nemopose.eval.figures.photo_overlay`).
    """
    from ..engine.checkpoint import weights_sha256
    from ..pose import PoseConfig
    from .evaluate import append_rows, check_settings_file, pose_settings_json, read_predictions

    pose_config = pose_config or PoseConfig(translation=True)
    # keyed by the resolved path, so that "photos/a.jpg" and "./photos/a.jpg" are one image
    key = lambda file: str(Path(file).resolve())  # noqa: E731
    if boxes is not None and not isinstance(boxes, dict):
        boxes = read_boxes(boxes)
    elif boxes is not None:
        given, boxes = boxes, {}
        for f, b in given.items():
            if key(f) in boxes:
                raise EvalError(f"boxes: {str(f)!r} names a file given already under another name; give each file once, "
                                "with a list of its boxes")
            boxes[key(f)] = _boxes_of(b, f"boxes[{str(f)!r}]")
    trained, dev = _load_model(checkpoint, device)
    focal, viewport = _inference_camera(trained, focal, viewport)
    files = image_files(inputs)
    size = _framing_size(trained, object_size) if boxes else None
    out_dir = Path(out_dir)
    poses_file = out_dir / "poses.jsonl"
    out_dir.mkdir(parents=True, exist_ok=True)
    solver = build_solver(trained, pose_config, dev, clutter_centers)
    settings = dict(
        checkpoint=str(trained.path), checkpoint_step=trained.step, category=trained.category,
        mesh_type=trained.mesh_type, pose=pose_settings_json(solver), clutter_centers=clutter_centers,
        focal=focal, viewport=viewport, overlays=overlays,
        weights_sha256=weights_sha256(trained.extractor, trained.mesh_model),  # a retrained run at the same step differs
    )
    if boxes:  # recorded only when given, so a folder made without boxes (or before them) resumes without
        settings.update(object_size=size)
    in_use = poses_file.is_file() and poses_file.stat().st_size > 0
    if in_use and not (out_dir / "infer-settings.json").is_file():
        raise EvalError(
            f"{poses_file} holds poses but {out_dir / 'infer-settings.json'} is missing, so what made them is unknown; "
            "use another --out, or delete poses.jsonl to solve them again"
        )
    # each finished row is checked against its box below (a boxes file may grow between runs, as a resumed
    # `detect` makes it); boxes_sha256 is the whole-file hash that folders of earlier versions recorded
    check_settings_file(out_dir / "infer-settings.json", settings, cosmetic=("checkpoint", "boxes_sha256"), in_use=in_use)
    if boxes:
        inputs_known = {key(path) for path in files}
        unmatched = [f for f in boxes if f not in inputs_known]
        if len(unmatched) == len(boxes):
            raise EvalError(
                f"none of the {len(boxes)} files that have boxes is one of the input images (first box: {unmatched[0]}; "
                f"first input: {key(files[0])}); a relative path in a boxes file is taken from that file's folder"
            )
        if unmatched:
            log.warning("%d of the %d files that have boxes are not among the inputs (first: %s)", len(unmatched), len(boxes), unmatched[0])
        without = sum(key(path) not in boxes for path in files)
        if without:
            log.info("%d of the %d images have no box: they are fitted into the crop whole", without, len(files))
        empty = sum(boxes.get(key(path)) == [] for path in files)
        if empty:
            log.info("%d of the %d images have an empty list of boxes: they get no pose", empty, len(files))
    items = infer_items(files, boxes)
    several = {key(path) for path in files if boxes and len(boxes.get(key(path)) or ()) > 1}  # files of several objects
    done = {(key(row["file"]), row.get("object", 0)): row for row in read_predictions(poses_file, key="file")}
    for path, obj, box in items:
        row = done.get((key(path), obj))
        if row is not None and row.get("box") != (list(box) if box is not None else None):
            what = f"{path} object {obj}" if key(path) in several else str(path)
            raise EvalError(
                f"{poses_file}: {what} was solved with box {row.get('box')} there, {list(box) if box is not None else None} "
                "now; use another --out, or delete its line to solve it again"
            )
    todo = [(path, obj, box) for path, obj, box in items if (key(path), obj) not in done]
    if len(todo) < len(items):
        log.info("%s holds the poses of %d of these %d %s already; solving the other %d", poses_file, len(items) - len(todo),
                 len(items), "objects" if several else "images", len(todo))
    taken = {row["overlay"] for row in done.values() if row.get("overlay")}  # by earlier runs into out_dir
    names = {}  # (file, object) -> overlay name, given as files are read (an unreadable file takes none)
    # a boxed photo also gets the whole photo with all its objects: its name, per file, kept by its rows
    photo_names = {key(row["file"]): row["photo_overlay"] for row in done.values() if row.get("photo_overlay")}
    taken |= set(photo_names.values())
    touched = set()  # boxed files with an object solved by this run: their photo overlay is (re)drawn
    H, W = trained.crop_size
    bar = None
    if progress and todo:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc="infer", unit="obj" if several else "img")
    unreadable = set()  # files that are not readable images: all their objects are skipped, warned of once
    for start in range(0, len(todo), batch_size):
        batch = todo[start : start + batch_size]
        rgb, part, read = [], [], {}  # read: this batch's images, each file read once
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
            label = f"{path} object {obj}" if key(path) in several else str(path)
            if box is not None:
                try:
                    _check_overlap(box, read[path], label)
                except EvalError as err:
                    log.warning("skipped %s", err)
                    continue
            rgb.append(read[path])
            part.append((path, obj, box))
            names[path, obj] = _overlay_name(f"{path.stem}_obj{obj}" if key(path) in several else path.stem, taken)
            if box is not None and overlays and key(path) not in photo_names:
                photo_names[key(path)] = _overlay_name(path.stem, taken, "_poses.png")
        if bar is not None:
            bar.update(len(batch) - len(part))
        if not part:
            continue
        solved, crops, result = _solve_rgb(trained, solver, rgb, focal, viewport, dev, [box for *_, box in part], size)
        rows = []
        for b, ((path, obj, _), rec) in enumerate(zip(part, solved)):
            row = dict(file=str(path), object=obj, **rec, overlay=names[path, obj] if overlays else None,
                       photo_overlay=photo_names.get(key(path)) if overlays and rec["box"] is not None else None)
            if overlays:
                overlay = mesh_overlay(crops[b], trained.meshes[rec["subtype"]], _camera(rec, focal, viewport))
                occ = occluder_image(result.silhouette[b].numpy(), result.occluder[b].numpy(), (H, W))
                save_png(out_dir / names[path, obj], np.concatenate([overlay, occ], axis=1))
            rows.append(row)
        # the overlays exist before their rows: a row on file means that object is finished
        append_rows(poses_file, rows)
        done.update(((key(row["file"]), row["object"]), row) for row in rows)
        touched.update(key(row["file"]) for row in rows if row["photo_overlay"])
        if bar is not None:
            bar.update(len(part))
    if bar is not None:
        bar.close()
    objects_of: dict[Path, list[int]] = {}  # each file's object numbers, in order (one pass, not one per photo)
    for path, obj, _ in items:
        objects_of.setdefault(path, []).append(obj)
    for path in files:  # after the batches: a photo's objects may span several
        name = photo_names.get(key(path))
        if name is None or not (key(path) in touched or not (out_dir / name).is_file()):
            continue
        solved = [done.get((key(path), obj)) for obj in objects_of.get(path, [])]
        solved = [row for row in solved if row is not None and row.get("box") is not None]
        if solved:
            objects = [(trained.meshes[row["subtype"]], _photo_camera(row, size), row["box"]) for row in solved]
            save_png(out_dir / name, photo_overlay(_read_rgb(path), objects))
    missing = [(path, obj) for path, obj, _ in items if (key(path), obj) not in done]
    if missing:
        what = "readable images" + (" (or their box misses them)" if boxes else "")
        noun = "objects" if several or len(items) != len(files) else "files"
        name = lambda path, obj: f"{path} object {obj}" if key(path) in several else str(path)  # noqa: E731
        if len(missing) == len(items):
            raise EvalError(f"none of the {len(items)} input {noun} got a pose: they are not {what} (first: {name(*missing[0])})")
        listed = ", ".join(name(*m) for m in missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
        log.warning("%d of the %d %s are not %s and have no pose: %s", len(missing), len(items), noun, what, listed)
    return [done[key(path), obj] for path, obj, _ in items if (key(path), obj) in done]
