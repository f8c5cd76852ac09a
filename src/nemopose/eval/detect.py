"""``nemopose detect``: object boxes for ``infer --boxes`` from torchvision's COCO detectors.

``infer`` frames an object like the training crops only when it knows the object's box
(:func:`~nemopose.eval.inference.box_crop`). For photos without boxes, a COCO-trained
Faster R-CNN from torchvision finds them: every PASCAL3D+ category is a COCO class
(:data:`COCO_CLASSES`; another category names its COCO classes itself). The boxes are
written as the JSON lines :func:`~nemopose.eval.inference.read_boxes` reads, one line per
image: ``{"file", "boxes", "scores", "labels"}``, best first. An image without detection
has ``"boxes": []``, and ``infer`` gives it no pose (an image missing from the file would
be fitted whole).

The weights come through the torch hub cache like the backbone's ImageNet weights: on a
machine without network, put the file named in the error there first.

Resumable: lines are appended per batch of images, and a rerun into the same file detects
only the images it does not list yet; ``<stem>.settings.json`` beside it refuses other
settings.
"""

from __future__ import annotations

import logging
import os
from functools import partial
from pathlib import Path
from typing import Callable, Sequence

import torch

from ..locks import FolderLock
from .store import EvalError, append_rows, check_settings_file

log = logging.getLogger(__name__)

__all__ = ["COCO_CLASSES", "DETECTORS", "coco_classes_for", "detect_boxes", "build_detector"]

#: PASCAL3D+ (and the synthetic benchmark's) categories -> the COCO classes that hold them.
COCO_CLASSES: dict[str, tuple[str, ...]] = {
    "aeroplane": ("airplane",),
    "bicycle": ("bicycle",),
    "boat": ("boat",),
    "bottle": ("bottle",),
    "bus": ("bus",),
    "car": ("car",),
    "chair": ("chair",),
    "diningtable": ("dining table",),
    "motorbike": ("motorcycle",),
    "sofa": ("couch",),
    "train": ("train",),
    "tvmonitor": ("tv",),
}

#: ``--detector`` -> (torchvision builder, weights); the 320 variant is the fast one for CPUs.
DETECTORS = {
    "fasterrcnn_resnet50_fpn_v2": ("fasterrcnn_resnet50_fpn_v2", "FasterRCNN_ResNet50_FPN_V2_Weights"),
    "fasterrcnn_mobilenet_v3_large_fpn": (
        "fasterrcnn_mobilenet_v3_large_fpn",
        "FasterRCNN_MobileNet_V3_Large_FPN_Weights",
    ),
    "fasterrcnn_mobilenet_v3_large_320_fpn": (
        "fasterrcnn_mobilenet_v3_large_320_fpn",
        "FasterRCNN_MobileNet_V3_Large_320_FPN_Weights",
    ),
}

#: Two boxes of the wanted classes that overlap by more than this (IoU) are one object
#: seen twice (e.g. as "car" and as "truck"); the lower-scored one is dropped.
SAME_OBJECT_IOU = 0.7


def _coco_names(name: str) -> list[str]:
    import torchvision.models.detection as tvd

    return list(getattr(tvd, DETECTORS[name][1]).COCO_V1.meta["categories"])


def coco_classes_for(category: str, coco_classes: Sequence[str] | None = None) -> tuple[str, ...]:
    """The COCO classes to keep for ``category``: ``coco_classes`` when given (each
    checked against COCO's names), else :data:`COCO_CLASSES`'s; EvalError for a category
    COCO does not name."""
    names = set(_coco_names("fasterrcnn_resnet50_fpn_v2"))
    if coco_classes:
        unknown = [c for c in coco_classes if c not in names]
        if unknown:
            known = ", ".join(sorted(n for n in names if n not in ("__background__", "N/A")))
            raise EvalError(f"--coco-class: {unknown[0]!r} is not a COCO class; the classes are: {known}")
        return tuple(coco_classes)
    if category not in COCO_CLASSES:
        if category in names:
            return (category,)
        raise EvalError(
            f"category {category!r} has no COCO class of its own; name the COCO classes to detect it as with "
            f"--coco-class (e.g. --coco-class truck), or give the boxes to infer --boxes yourself"
        )
    return COCO_CLASSES[category]


def build_detector(name: str, device, progress: bool = False):
    """torchvision's detector ``name`` (a :data:`DETECTORS` key) with its COCO weights,
    in eval mode on ``device``; PretrainedWeightsUnavailable names the cache file when
    the weights cannot be had."""
    import torchvision.models.detection as tvd

    from ..model.backbone import load_torchvision_weights

    builder, weights_enum = DETECTORS[name]
    weights = getattr(tvd, weights_enum).COCO_V1
    net = getattr(tvd, builder)(weights=None, weights_backbone=None, num_classes=len(weights.meta["categories"]))
    net = load_torchvision_weights(
        net, weights, f"the COCO weights of {name}", "or give the boxes to infer --boxes yourself.", progress
    )
    return net.eval().to(device)


def _keep(
    output: dict, wanted: set[int], min_score: float, max_objects: int | None
) -> list[tuple[list[float], float, int]]:
    """One image's detections of the ``wanted`` label ids scoring at least ``min_score``,
    an object seen as two classes once, best first, at most ``max_objects``:
    ``[(box, score, label id), ...]``. Boxes with a side under a pixel, which ``infer``
    refuses (:data:`~nemopose.eval.inference.MIN_BOX_SIDE`), are left out."""
    from torchvision.ops import nms

    from .inference import MIN_BOX_SIDE

    boxes, scores, labels = (output[k].detach().float().cpu() for k in ("boxes", "scores", "labels"))
    labels = labels.long()
    chosen = torch.tensor([int(label) in wanted for label in labels], dtype=torch.bool) & (scores >= min_score)
    sides = (boxes[:, 2:] - boxes[:, :2]).reshape(-1, 2)
    chosen &= (sides >= MIN_BOX_SIDE).all(1)
    boxes, scores, labels = boxes[chosen], scores[chosen], labels[chosen]
    order = nms(boxes, scores, SAME_OBJECT_IOU)  # sorted by score, best first
    if max_objects is not None:
        order = order[:max_objects]
    return [(boxes[k].tolist(), float(scores[k]), int(labels[k])) for k in order]


def detect_boxes(
    inputs,
    out_file,
    category: str,
    *,
    coco_classes: Sequence[str] | None = None,
    detector: str | Callable = "fasterrcnn_resnet50_fpn_v2",
    min_score: float = 0.5,
    max_objects: int | None = None,
    batch_size: int = 4,
    device: str = "auto",
    progress: bool = False,
) -> dict[str, list[tuple[float, float, float, float]]]:
    """Detect the objects of ``category`` in plain images and append them to ``out_file``
    (JSON lines for :func:`~nemopose.eval.inference.read_boxes`).

    Args:
        inputs: image files or folders (as ``infer`` takes them).
        out_file: the boxes file to write (a rerun continues it).
        category: the model's category; its COCO classes are :data:`COCO_CLASSES`'s
            unless ``coco_classes`` names them.
        detector: a :data:`DETECTORS` name, or a callable with torchvision's detection
            interface (a list of (3, H, W) float RGB tensors in [0, 1], on ``device``
            -> one dict per image with ``boxes`` (K, 4) in pixels, ``scores`` (K,) and
            ``labels`` (K,) COCO label ids); a callable is not moved to ``device``.
        min_score: the detector's least score to keep a box.
        max_objects: at most this many boxes per image (the best ones; None: all).
    Returns:
        What :func:`~nemopose.eval.inference.read_boxes` returns for ``out_file``: per
        resolved image path its boxes, best first ([] for an image without detection).
    Raises:
        EvalError: a category without COCO class, settings other than those the file
            was made with, or no readable image.
    """
    from ..engine.distributed import resolve_device
    from .inference import image_files, read_boxes

    if not (0.0 <= float(min_score) <= 1.0):
        raise EvalError(f"min_score must be in [0, 1]; got {min_score!r}")
    if max_objects is not None and int(max_objects) < 1:
        raise EvalError(f"max_objects must be at least 1; got {max_objects!r}")
    if isinstance(detector, str) and detector not in DETECTORS:
        raise EvalError(f"detector must be one of {', '.join(sorted(DETECTORS))} (or a callable); got {detector!r}")
    classes = coco_classes_for(category, coco_classes)
    names = _coco_names("fasterrcnn_resnet50_fpn_v2")  # the label ids of every COCO_V1 detector
    keep = partial(_keep, wanted={names.index(c) for c in classes}, min_score=float(min_score), max_objects=max_objects)
    files = image_files(inputs)
    out_file = Path(out_file)
    settings = dict(
        detector=detector if isinstance(detector, str) else getattr(detector, "__name__", repr(detector)),
        coco_classes=list(classes),
        min_score=float(min_score),
        max_objects=max_objects,
    )
    if out_file.suffix.lower() == ".csv":
        raise EvalError(f"{out_file}: detect writes JSON lines (with scores); give a file name not ending in .csv")
    dev = resolve_device(device) if isinstance(device, str) else torch.device(device)
    # one writer per boxes file, for the whole run
    with FolderLock.acquire(out_file, file=True, what="nemopose detect", error=EvalError):
        todo = _images_to_do(out_file, files, settings)
        net = build_detector(detector, dev, progress) if isinstance(detector, str) and todo else detector
        unreadable = _detect_all(todo, net, dev, keep, names, out_file, batch_size, progress)
    if unreadable and len(unreadable) == len(files):
        raise EvalError(f"none of the {len(files)} input files is a readable image (first: {unreadable[0]})")
    if unreadable:
        log.warning(
            "%d of the %d files are not readable images and have no boxes: %s",
            len(unreadable),
            len(files),
            ", ".join(map(str, unreadable[:5])) + (" ..." if len(unreadable) > 5 else ""),
        )
    return read_boxes(out_file) if out_file.is_file() and out_file.stat().st_size > 0 else {}


def _detect_all(todo: Sequence[Path], net, device, keep, names, out_file: Path, batch_size: int, progress: bool):
    """Detect in the image files ``todo``, in batches, appending their lines to
    ``out_file``; returns the files that are not readable images."""
    bar = None
    if progress and todo:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc="detect", unit="img")
    unreadable = []
    for start in range(0, len(todo), batch_size):
        unreadable += _detect_batch(todo[start : start + batch_size], net, device, keep, names, out_file)
        if bar is not None:
            bar.update(len(todo[start : start + batch_size]))
    if bar is not None:
        bar.close()
    return unreadable


def _images_to_do(out_file: Path, files: Sequence[Path], settings: dict) -> list[Path]:
    """The ``files`` that the boxes file ``out_file`` does not list yet, after refusing
    other ``settings`` than those of ``<stem>.settings.json`` beside it (written when new)."""
    from .inference import read_boxes

    out_file.parent.mkdir(parents=True, exist_ok=True)
    in_use = out_file.is_file() and out_file.stat().st_size > 0
    check_settings_file(out_file.with_name(f"{out_file.stem}.settings.json"), settings, cosmetic=(), in_use=in_use)
    if in_use:
        append_rows(out_file, [])  # cuts a torn last line, the image a killed run was writing
    listed = set(read_boxes(out_file)) if out_file.is_file() and out_file.stat().st_size > 0 else set()
    todo = [path for path in files if str(path.resolve()) not in listed]
    if len(todo) < len(files):
        log.info(
            "%s lists %d of these %d images already; detecting in the other %d",
            out_file,
            len(files) - len(todo),
            len(files),
            len(todo),
        )
    return todo


def _detect_batch(
    paths: Sequence[Path], net, device, keep: Callable, names: Sequence[str], out_file: Path
) -> list[Path]:
    """Detect in one batch of image files and append their lines to ``out_file`` (``keep``:
    an output's boxes to keep, :func:`_keep`; ``names``: COCO's class names by label id).
    Returns the files that are not readable images (skipped with a warning)."""
    from .inference import _read_rgb

    part, images, unreadable = [], [], []
    for path in paths:
        try:
            rgb = _read_rgb(path)
        except EvalError as err:
            log.warning("skipped %s", err)
            unreadable.append(path)
            continue
        part.append(path)
        images.append(torch.from_numpy(rgb).permute(2, 0, 1).float().div(255).to(device))
    if part:
        with torch.no_grad():
            outputs = net(images)
        rows = []
        for path, output in zip(part, outputs):
            # relative to the boxes file's folder, as read_boxes takes it: the two can move together
            name = os.path.relpath(path.resolve(), out_file.parent.resolve())
            found = keep(output)
            rows.append(
                dict(
                    file=name,
                    boxes=[f[0] for f in found],
                    scores=[f[1] for f in found],
                    labels=[names[f[2]] for f in found],
                )
            )
        append_rows(out_file, rows)
    return unreadable
