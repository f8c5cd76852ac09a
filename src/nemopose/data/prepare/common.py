"""Shared machinery of ``nemopose prepare``: plans, skips, the worker pool, the writer.

A preparation runs in two parallel phases over a process pool:

1. **plan** (one task per annotation file): read the annotation, pick the object, resolve
   the pose (degrees -> radians, documented fallbacks) into a :class:`CropPlan` in
   original-image pixels, or a :class:`Problem` (a skipped item and its reason);
2. **crop** (one job per source image): decode the image, cut the PASCAL3D+ crop of every
   plan that uses it (:mod:`nemopose.data.crop`), write image and masks atomically and
   return the record in crop pixels.

Then the driver writes the meshes, every split's ``records.jsonl`` (atomically, at the
end), a ``prepare_problems.jsonl`` listing each skipped item, and the manifest last, with
the summary (counts per split: kept, skipped by reason, fallbacks by field) under
``created.summary``. A rerun into the same folder resumes: crops whose files exist with
the right size are not recomputed (records are always rebuilt from the annotations, which
is cheap). With ``strict`` the first problem stops the run with a :class:`PrepareError`
naming the file and the field; nothing is left half-written (every file is written to a
temporary name and renamed; stale temporary files of a killed run are removed on rerun).
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import math
import os
import re
from collections import Counter, defaultdict
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from ...locks import LOCK_FILE, FolderLock
from ...prepare_options import PrepareOptions
from ...settings import first_difference, name_problem
from ..crop import apply_crop, crop_mask, crop_window
from ..format import (
    CategoryInfo,
    FileFieldError,
    Manifest,
    PreparedFormatError,
    Record,
    atomic_write_bytes,
    atomic_write_text,
    mesh_paths,
    read_manifest,
    records_path,
    rgb_array,
    split_seen_unseen,
    write_manifest,
    write_records,
)

log = logging.getLogger(__name__)

__all__ = [
    "PrepareError",
    "REASONS",
    "Problem",
    "Skip",
    "SourcePose",
    "CropPlan",
    "PlanBatch",
    "PrepareResult",
    "PrepareOptions",
    "CategoryPlan",
    "parse_crop_size",
    "auto_crop_size",
    "default_workers",
    "load_cad_folder",
    "write_meshes",
    "run_preparation",
    "format_summary",
    "image_name",
    "mask_name",
    "valid_id",
    "read_id_list",
    "check_object",
]

#: Skip reasons (the keys of ``summary[category][split]['skipped']``) and what they mean.
REASONS = {
    "missing_annotation": "the annotation file does not exist",
    "bad_annotation": "the annotation file, or a field of the chosen object, cannot be read",
    "no_objects": "the annotation lists no objects",
    "other_class": "the object to use (object 0) is of another class",
    "missing_viewpoint": "the object has no viewpoint",
    "missing_field": "a required viewpoint field is empty",
    "coarse_only": "distance == 0: only the coarse viewpoint is annotated (see --coarse-fallback)",
    "missing_bbox": "the object has no bounding box",
    "bad_bbox": "the bounding box has no positive width or height",
    "missing_cad_index": "the object has no CAD subtype (cad_index is empty)",
    "bad_cad_index": "cad_index is not one of the CAD models found",
    "missing_image": "the image file does not exist",
    "bad_image": "the image file cannot be decoded",
    "missing_list": "an image list of the split does not exist",
    "missing_occlusion_annotation": "the OccludedPASCAL3D+ .npz file does not exist",
    "bad_occlusion_annotation": "the OccludedPASCAL3D+ .npz file or one of its arrays cannot be used",
    "size_mismatch": "the occluded image or its masks differ in size from the original annotation",
    "bad_id": "the image id is not a safe file name",
}

_MARKER = "prepare.json"
_PROBLEMS_FILE = "prepare_problems.jsonl"
_SAFE_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")


class PrepareError(FileFieldError):
    """Preparation cannot go on; the message names the file and, where known, the field.

    Attributes:
        path, field: where the problem is; reason: a key of :data:`REASONS` or None.
    """

    def __init__(self, path, message: str | None = None, field_name: str | None = None, reason: str | None = None):
        super().__init__(path, message, field_name)  # one argument: rebuilt from its text
        self.reason = reason


@dataclass(frozen=True)
class Problem:
    """One skipped item (an object, an image or a list file) and why.

    Attributes:
        reason: a key of :data:`REASONS`.
        path: the file at fault; field: the field inside it (MATLAB style) or None.
        message: what is wrong, for people.
        category, split: where the item would have gone (``"*"`` when not known, e.g. an
            unreadable ObjectNet3D annotation whose classes are unknown).
        id: the image id, or None.
    """

    reason: str
    path: str
    message: str
    field: str | None = None
    category: str = "*"
    split: str = "*"
    id: str | None = None

    def __post_init__(self):
        if self.reason not in REASONS:
            raise ValueError(f"unknown skip reason {self.reason!r}; expected one of {sorted(REASONS)}")

    def to_json(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if v is not None}

    def error(self) -> PrepareError:
        what = f"{self.category}/{self.split} {self.id}: " if self.id else ""
        return PrepareError(self.path, f"{what}{self.message} [{self.reason}]", self.field, self.reason)


class Skip(Exception):
    """Raised inside a plan task to skip the current item (turned into a :class:`Problem`)."""

    def __init__(self, reason: str, path, message: str, field_name: str | None = None):
        super().__init__(message)
        self.reason = reason
        self.path = str(path)
        self.message = message
        self.field = field_name

    def problem(self, category: str, split: str, rid: str | None) -> Problem:
        return Problem(self.reason, self.path, self.message, self.field, category, split, rid)


@dataclass(frozen=True)
class SourcePose:
    """A resolved viewpoint in the original image.

    Attributes:
        azimuth, elevation, theta: radians.
        distance: what the record stores (> 0).
        focal, viewport: annotated (or default) focal and viewport ``M``.
        principal: ``(px, py)`` in original-image pixels (used as annotated, see
            ``docs/conventions.md``).
        rate: the resize rate to the crop (``distance / 5``, or the box fallback).
    """

    azimuth: float
    elevation: float
    theta: float
    distance: float
    focal: float
    viewport: float
    principal: tuple[float, float]
    rate: float


@dataclass(frozen=True)
class CropPlan:
    """Everything needed to cut one crop and write its record (original-image pixels).

    Attributes:
        category, split, id: where the record goes (``id`` unique within the split).
        order: sort key of the record within its split (list order).
        source_image: absolute path of the image to crop.
        pose: the resolved viewpoint.
        bbox: ``(x1, y1, x2, y2)`` object box, original pixels.
        cad_index: 1-based CAD subtype.
        level: occlusion level 0-3.
        extra: extra record keys (provenance, flags).
        fallbacks: viewpoint fields that took a default (counted in the summary).
        occlusion_file: the OccludedPASCAL3D+ ``.npz`` with the occluder and object masks.
        expected_size: ``(H, W)`` the annotation gives for the image, or None.
        crop_size: ``(H, W)`` of the crop, set by the driver before cropping.
        keypoints: the object's 2D keypoints ``((name, x, y, visible), ...)`` in
            original-image pixels (mapped into the crop with the image; ``visible`` then
            also needs the crop to hold the point), or None when it has none.
    """

    category: str
    split: str
    id: str
    order: tuple
    source_image: str
    pose: SourcePose
    bbox: tuple[float, float, float, float]
    cad_index: int
    level: int = 0
    extra: dict = field(default_factory=dict)
    fallbacks: tuple[str, ...] = ()
    occlusion_file: str | None = None
    expected_size: tuple[int, int] | None = None
    crop_size: tuple[int, int] | None = None
    keypoints: tuple | None = None

    @property
    def key(self) -> tuple[str, str, str]:
        return (self.category, self.split, self.id)


@dataclass
class PlanBatch:
    """What one plan task produced.

    Attributes:
        plans: crops to make; problems: skipped items;
        ignored: ``(category, split, what)`` for items left out on purpose (objects of
            classes not being prepared, further objects of an image, repeated list lines).
    """

    plans: list = field(default_factory=list)
    problems: list = field(default_factory=list)
    ignored: list = field(default_factory=list)


@dataclass(frozen=True)
class CategoryPlan:
    """One category to prepare.

    Attributes:
        name: category name.
        cad_models: the undecimated CAD subtypes (subtype 1 first).
        splits: the splits to write (``train_seen``/``test_seen``/``test_unseen`` are
            derived from ``train``/``test`` and need not be listed).
        crop_size: ``(H, W)``, or None to derive it from the annotations
            (:func:`auto_crop_size`).
        keypoints: the CAD models' 3D keypoints
            (:class:`~nemopose.data.keypoints.CategoryKeypoints`), written as
            ``<category>/keypoints.json``, or None.
    """

    name: str
    cad_models: tuple
    splits: tuple[str, ...]
    crop_size: tuple[int, int] | None = None
    keypoints: object | None = None


@dataclass(frozen=True)
class PrepareResult:
    """What a preparation wrote: the manifest, the summary and every skipped item."""

    out: Path
    manifest: Manifest
    summary: dict
    problems: tuple[Problem, ...]


# -- small helpers ------------------------------------------------------------------------


def valid_id(rid: str) -> bool:
    """True when ``rid`` can be used as a file name (letters, digits, ``_ . -``)."""
    return bool(_SAFE_ID.match(rid))


def image_name(split: str, rid: str) -> str:
    """Record path of a crop, relative to ``<out>/<category>``."""
    return f"{split}/images/{rid}.jpg"


def mask_name(split: str, rid: str, what: str) -> str:
    """Record path of a mask (``what``: ``object`` or ``occluder``)."""
    return f"{split}/masks/{rid}_{what}.png"


def read_id_list(path) -> list[str]:
    """Ids of an image list (one per line, blank lines skipped), in order."""
    return [
        line.strip() for line in Path(path).read_text(encoding="utf-8", errors="replace").splitlines() if line.strip()
    ]


def check_object(obj, path, num_subtypes: int) -> tuple[tuple[float, float, float, float], int]:
    """The box and CAD subtype of an annotated object, or :class:`Skip`.

    Args:
        obj: an :class:`~nemopose.data.prepare.annotation.ObjectAnnotation`.
        num_subtypes: CAD models found for the class (``cad_index`` must be 1..this).
    Returns:
        ``(bbox, cad_index)``.
    """
    if obj.error is not None:
        raise Skip("bad_annotation", path, obj.error.reason_message, obj.error.field)
    if obj.bbox is None:
        raise Skip("missing_bbox", path, "the bounding box is empty", obj.field_name("bbox"))
    x1, y1, x2, y2 = obj.bbox
    if not (x2 > x1 and y2 > y1):
        raise Skip("bad_bbox", path, f"expected x2 > x1 and y2 > y1; got {list(obj.bbox)}", obj.field_name("bbox"))
    if obj.cad_index is None:
        raise Skip("missing_cad_index", path, "cad_index is empty", obj.field_name("cad_index"))
    if not 1 <= obj.cad_index <= num_subtypes:
        raise Skip(
            "bad_cad_index",
            path,
            f"cad_index {obj.cad_index} is not in 1..{num_subtypes} (the CAD models found)",
            obj.field_name("cad_index"),
        )
    return obj.bbox, obj.cad_index


#: The source datasets' folders: name -> (the sub-folders preparation needs, the option that takes it).
SOURCE_LAYOUTS = {
    "PASCAL3D+": (("Annotations", "Images", "Image_sets", "CAD"), "nemopose prepare pascal3d --root"),
    "ObjectNet3D": (("Annotations", "Images", "Image_sets", "CAD/off"), "nemopose prepare objectnet3d --root"),
    "OccludedPASCAL3D+": (("images", "annotations", "lists"), "nemopose prepare pascal3d --occluded-root"),
}


def _looks_like(folder: Path, dataset: str) -> bool:
    """Whether ``folder`` is ``dataset``'s: its sub-folders, and what tells PASCAL3D+ and
    ObjectNet3D apart (PASCAL3D+'s per-class ``<cls>_imagenet_train.txt`` lists,
    ObjectNet3D's ``CAD/off``)."""
    if not all((folder / sub).is_dir() for sub in SOURCE_LAYOUTS[dataset][0]):
        return False
    if dataset == "PASCAL3D+":
        return any((folder / "Image_sets").glob("*_imagenet_train.txt"))
    return True


def check_source_layout(root: Path, dataset: str, option: str) -> None:
    """PrepareError unless ``root`` has the sub-folders ``dataset`` needs
    (:data:`SOURCE_LAYOUTS`; ``option`` is the flag that gave it), saying what it is
    instead: a folder above the dataset (naming the sub-folder to give), or another
    dataset's folder (naming its command)."""
    subs = SOURCE_LAYOUTS[dataset][0]
    where = root.resolve()
    missing = [sub for sub in subs if not (root / sub).is_dir()]
    other = next((name for name in SOURCE_LAYOUTS if name != dataset and _looks_like(where, name)), None)
    a = lambda name: f"an {name}" if name[0] in "AEIOU" else f"a {name}"  # noqa: E731
    if not missing:
        if other is not None and not _looks_like(where, dataset):  # ObjectNet3D has PASCAL3D+'s folders too
            raise PrepareError(
                where, f"given as {option}, but this is {a(other)} folder: give it to {SOURCE_LAYOUTS[other][1]}"
            )
        return
    children = [c for c in sorted(where.iterdir()) if c.is_dir()] if where.is_dir() else []
    inside = [c for c in children if _looks_like(c, dataset)]
    hint = ""
    if inside:
        hint = f"; {inside[0]} is one: give {option} {inside[0]}"
    elif _looks_like(where.parent, dataset):
        hint = f"; the folder above it is one: give {option} {where.parent}"
    elif other is not None:
        hint = f"; this is {a(other)} folder: give it to {SOURCE_LAYOUTS[other][1]}"
    raise PrepareError(
        where, f"given as {option}, but not {a(dataset)} folder: it has no {missing[0]} (needs {', '.join(subs)}){hint}"
    )


def unknown_name_hint(name: str, known) -> str:
    """`` (did you mean 'car'?)`` for a close match of ``name`` among ``known``, else ''."""
    import difflib

    close = difflib.get_close_matches(name, list(known), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def default_workers() -> int:
    """``min(4, number of CPUs)``."""
    return max(1, min(4, os.cpu_count() or 1))


def parse_crop_size(text: str) -> tuple[int, int]:
    """``"HxW"`` (or ``"H,W"``) -> ``(H, W)`` positive integers."""
    match = re.fullmatch(r"\s*(\d+)\s*[xX,]\s*(\d+)\s*", str(text))
    if match is None:
        raise ValueError(f"expected a crop size as HxW, e.g. 256x672; got {text!r}")
    h, w = int(match.group(1)), int(match.group(2))
    if h <= 0 or w <= 0:
        raise ValueError(f"expected a positive crop size; got {text!r}")
    return h, w


def auto_crop_size(
    plans: Iterable[CropPlan], quantile: float = 0.95, multiple: int = 32, min_side: int = 64, max_side: int = 1024
) -> tuple[int, int]:
    """A crop size for a class without a published one, from its annotations.

    The crop is centred on the principal point, so an object needs, per axis, twice its
    farthest box edge from the principal point, at crop scale (``rate``). The size is the
    ``quantile`` of that need over ``plans``, rounded up to a multiple of ``multiple``
    (the backbone strides) and clipped to ``[min_side, max_side]``.

    Returns:
        ``(H, W)``; ``(256, 256)`` when there are no plans.
    """
    heights, widths = [], []
    for p in plans:
        px, py = p.pose.principal
        x1, y1, x2, y2 = p.bbox
        widths.append(2.0 * max(px - x1, x2 - px, 0.0) * p.pose.rate)
        heights.append(2.0 * max(py - y1, y2 - py, 0.0) * p.pose.rate)
    if not widths:
        return (256, 256)

    def side(values):
        need = float(np.quantile(np.asarray(values), quantile))
        return int(min(max(multiple * math.ceil(need / multiple), min_side), max_side))

    return side(heights), side(widths)


# -- meshes -------------------------------------------------------------------------------

_CAD_NAME = re.compile(r"^(\d{2})\.off$")


def load_cad_folder(folder) -> list:
    """The CAD subtypes ``01.off, 02.off, ...`` of a folder (other files are ignored).

    Raises:
        PrepareError: no such files, a gap in the numbering (``cad_index`` addresses
            models by number), or a file that cannot be parsed.
    """
    from ...mesh import read_off

    folder = Path(folder)
    numbered = {}
    for path in folder.iterdir() if folder.is_dir() else ():
        match = _CAD_NAME.match(path.name)
        if match and path.is_file() and int(match.group(1)) >= 1:
            numbered[int(match.group(1))] = path
    if not numbered:
        raise PrepareError(folder, "expected CAD models named 01.off, 02.off, ...; found none")
    missing = sorted(set(range(1, max(numbered) + 1)) - set(numbered))
    if missing:
        raise PrepareError(
            folder,
            f"CAD models are numbered 1..{max(numbered)} but {', '.join(f'{m:02d}.off' for m in missing)} is missing",
        )
    models = []
    for k in sorted(numbered):
        try:
            models.append(read_off(numbered[k]))
        except (OSError, ValueError) as err:
            raise PrepareError(numbered[k], f"cannot read the CAD model: {err}") from None
        if models[-1].num_vertices == 0 or models[-1].num_faces == 0:
            raise PrepareError(numbered[k], "the CAD model has no vertices or no faces")
    return models


def write_meshes(
    out, category: str, cad_models: Sequence, cad_vertices: int = 1700, cuboid_vertices: int = 1000
) -> dict[str, int]:
    """Write ``cad`` (each model decimated to about ``cad_vertices``), ``multi_cuboid`` and
    ``single_cuboid`` (both fitted to the *undecimated* models) atomically.

    Returns:
        mesh type -> number of ``.off`` files written.
    """
    from ...mesh import decimate, multi_cuboid, single_cuboid, write_off

    models = list(cad_models)
    meshes = {
        "cad": [decimate(m, cad_vertices) for m in models],
        "multi_cuboid": list(multi_cuboid(models, cuboid_vertices)),
        "single_cuboid": [single_cuboid(models, cuboid_vertices)],
    }
    counts = {}
    for mesh_type, items in meshes.items():
        for path, mesh in zip(mesh_paths(out, category, mesh_type, len(items)), items):
            write_off(mesh, path)
        counts[mesh_type] = len(items)
    return counts


# -- the crop job (phase 2) ------------------------------------------------------------------


@dataclass(frozen=True)
class _Outcome:
    key: tuple
    record: dict | None = None
    problem: Problem | None = None
    notes: tuple[str, ...] = ()


_SIGNATURE_KEY = "nemopose-crop"


#: version of the rule that reads OccludedPASCAL3D+ masks; 2: grey masks cut at half range
MASK_RULE = 2


def _signature(*parts) -> str:
    """A short hash of what a crop depends on, stored in the file to validate a resume."""
    return hashlib.sha1(json.dumps(parts, sort_keys=True, default=str).encode("utf-8")).hexdigest()[:16]


def _stored_signature(path: Path, size_hw) -> str | None:
    """The signature of a finished output of size ``(H, W)``, or None (missing, wrong size,
    unreadable, made by something else)."""
    from PIL import Image

    if not path.is_file():
        return None
    try:
        with Image.open(path) as im:
            if (im.height, im.width) != tuple(size_hw):
                return None
            value = im.info.get("comment") if im.format == "JPEG" else im.info.get(_SIGNATURE_KEY)
    except (OSError, ValueError, SyntaxError):
        return None
    if isinstance(value, bytes):
        value = value.decode("ascii", errors="replace")
    if isinstance(value, str) and value.startswith(f"{_SIGNATURE_KEY}:"):
        return value.split(":", 1)[1]
    return None


def _save_jpeg(path: Path, image: np.ndarray, quality: int, signature: str) -> None:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="JPEG", quality=quality, comment=f"{_SIGNATURE_KEY}:{signature}")
    atomic_write_bytes(path, buf.getvalue())


def _save_mask(path: Path, mask: np.ndarray, signature: str) -> None:
    """A 1-bit PNG (as :func:`nemopose.data.format.save_mask`) carrying the signature."""
    from PIL import Image, PngImagePlugin

    info = PngImagePlugin.PngInfo()
    info.add_text(_SIGNATURE_KEY, f"{_SIGNATURE_KEY}:{signature}")
    buf = io.BytesIO()
    Image.fromarray(np.asarray(mask, dtype=bool)).save(buf, format="PNG", pnginfo=info)
    atomic_write_bytes(path, buf.getvalue())


def _problem(plan: CropPlan, reason: str, path, message: str, field_name: str | None = None) -> _Outcome:
    return _Outcome(
        plan.key, problem=Problem(reason, str(path), message, field_name, plan.category, plan.split, plan.id)
    )


@dataclass(frozen=True)
class ImageJob:
    """Crop every plan of one source image into ``out``.

    An output is reused when it exists with the crop size and carries the signature of
    the same source, resize rate, principal point, crop size and JPEG quality (a JPEG
    comment / PNG text chunk); otherwise it is (re)written atomically.
    """

    source: str
    plans: tuple
    out: str
    jpeg_quality: int = 95

    def run(self) -> list[_Outcome]:
        from PIL import Image

        source = Path(self.source)
        if not source.is_file():
            return [_problem(p, "missing_image", source, "image file does not exist") for p in self.plans]
        bad = (OSError, ValueError, SyntaxError, Image.DecompressionBombError)
        try:
            with Image.open(source) as im:
                size = (im.height, im.width)
        except bad as err:
            return [
                _problem(p, "bad_image", source, f"cannot decode the image ({type(err).__name__}: {err})")
                for p in self.plans
            ]
        out = Path(self.out)
        todo = [not self._image_done(p, out, size) for p in self.plans]
        rgb = None
        if any(todo):
            try:
                with Image.open(source) as im:
                    im.load()
                    rgb = rgb_array(im)
            except bad as err:
                return [
                    _problem(p, "bad_image", source, f"cannot decode the image ({type(err).__name__}: {err})")
                    for p in self.plans
                ]
        return [self._crop(p, out, rgb, size, not t) for p, t in zip(self.plans, todo)]

    def _geometry(self, plan: CropPlan, size) -> list:
        return [
            plan.extra.get("source_image"),
            list(size),
            plan.pose.rate,
            list(plan.pose.principal),
            list(plan.crop_size),
        ]

    def _image_done(self, plan: CropPlan, out: Path, size) -> bool:
        path = out / plan.category / image_name(plan.split, plan.id)
        return _stored_signature(path, plan.crop_size) == _signature(
            "image", self._geometry(plan, size), self.jpeg_quality
        )

    def _crop(self, plan: CropPlan, out: Path, rgb, size, done: bool) -> _Outcome:
        """Cut one plan's crop (and masks) from the decoded image ``rgb`` of ``size``
        (``done``: the crop file is already right) and return its record, or the
        problem that skips it (nothing is written for a skipped plan)."""
        notes = list(plan.fallbacks)
        try:
            _check_image_size(plan, self.source, size, notes)
            window = crop_window(size, plan.pose.principal, plan.pose.rate, plan.crop_size)
            extra = dict(plan.extra)
            extra.update({"resize_rate": plan.pose.rate, "original_size": [int(size[0]), int(size[1])]})
            object_rel = occluder_rel = None
            occlusion = 0.0 if plan.level == 0 else None
            if plan.occlusion_file is not None:
                object_rel, occluder_rel, occlusion = self._occlusion_masks(plan, out, size, window, extra, notes)
        except Skip as skip:
            return _Outcome(plan.key, problem=skip.problem(*plan.key))
        if not done:
            _save_jpeg(
                out / plan.category / image_name(plan.split, plan.id),
                apply_crop(rgb, window),
                self.jpeg_quality,
                _signature("image", self._geometry(plan, size), self.jpeg_quality),
            )
        if notes:
            extra["fallbacks"] = sorted(set(notes))
        record = _crop_record(plan, window, extra, object_rel, occluder_rel, occlusion)
        return _Outcome(plan.key, record=record.to_json(), notes=tuple(sorted(set(notes))))

    def _occlusion_masks(self, plan: CropPlan, out: Path, size, window, extra: dict, notes: list):
        """Read an occluded plan's ``.npz``, write its cropped occluder (and object) masks
        unless they are already right, and add the occlusion measures to ``extra``.

        Returns:
            ``(object mask path or None, occluder mask path, occlusion ratio or None)``,
            the paths relative to the category folder.
        Raises:
            Skip: an unreadable ``.npz`` or masks of another size than the image.
        """
        from .occluded import OcclusionFileError, read_occlusion_file

        try:
            occ = read_occlusion_file(plan.occlusion_file)
        except OcclusionFileError as err:
            raise Skip("bad_occlusion_annotation", err.path, err.reason_message, err.field) from None
        if occ.occluder_mask.shape != tuple(size):
            mask_h, mask_w = occ.occluder_mask.shape
            raise Skip(
                "size_mismatch", plan.occlusion_file,
                f"occluder_mask is {mask_h}x{mask_w} but the image is {size[0]}x{size[1]}", "occluder_mask",
            )  # fmt: skip
        if occ.image_size is not None and occ.image_size != tuple(size):
            raise Skip(
                "size_mismatch", plan.occlusion_file,
                f"box gives an image of {occ.image_size[0]}x{occ.image_size[1]} but the image is {size[0]}x{size[1]}",
                "box",
            )  # fmt: skip
        occlusion = 0.0 if plan.level == 0 else None  # the ratio, where the object mask gives it
        object_mask = occ.object_mask
        if object_mask is None or object_mask.shape != tuple(size):
            object_mask = None
            notes.append("object_mask")  # no usable object mask: the occlusion ratio is unknown
        occluder = occ.occluder_mask
        extra["box_occlusion"] = _box_fraction(occluder, plan.bbox)
        if object_mask is not None and object_mask.any():
            occlusion = float((object_mask & occluder).sum() / object_mask.sum())
            background = ~object_mask
            extra["background_occlusion"] = float((background & occluder).sum() / max(int(background.sum()), 1))
        if occ.source is not None:
            extra["occluded_source"] = occ.source
        # MASK_RULE: how the .npz masks are read (occluded._mask); a change remakes the files
        mask_sig = _signature("mask", MASK_RULE, self._geometry(plan, size), plan.extra.get("occlusion_annotation"))
        occluder_rel, object_rel = mask_name(plan.split, plan.id, "occluder"), None
        masks = [(occluder_rel, occluder)]
        if object_mask is not None:
            object_rel = mask_name(plan.split, plan.id, "object")
            masks.append((object_rel, object_mask))
        cat = out / plan.category
        for rel, mask in masks:
            if _stored_signature(cat / rel, plan.crop_size) != mask_sig:
                _save_mask(cat / rel, crop_mask(mask, window), mask_sig)
        return object_rel, occluder_rel, occlusion


def _check_image_size(plan: CropPlan, source: str, size, notes: list) -> None:
    """Compare the decoded image's ``size`` with the one the annotation gives: an
    occluded image must have the original's frame (the crop window comes from the
    original annotation; :class:`Skip` ``size_mismatch``); elsewhere the annotation's
    ``imgsize`` is informative only (noted as ``imgsize_mismatch``)."""
    if plan.expected_size is None or tuple(plan.expected_size) == tuple(size):
        return
    if plan.occlusion_file is not None:
        expected_h, expected_w = plan.expected_size
        raise Skip(
            "size_mismatch", source,
            f"the occluded image is {size[0]}x{size[1]} but the original annotation says {expected_h}x{expected_w}",
            "record.imgsize",
        )  # fmt: skip
    notes.append("imgsize_mismatch")


def _crop_keypoints(plan: CropPlan, window) -> tuple | None:
    """A plan's keypoints in crop pixels (visible only where the crop holds them)."""
    from ..format import Keypoint

    if plan.keypoints is None:
        return None
    H, W = plan.crop_size
    out = []
    for name, x, y, visible in plan.keypoints:
        cx, cy = (float(v) for v in window.to_crop(np.array([[x, y]], dtype=np.float64))[0])
        out.append(Keypoint(name, cx, cy, bool(visible) and 0 <= cx < W and 0 <= cy < H))
    return tuple(out)


def _crop_record(plan: CropPlan, window, extra: dict, object_rel, occluder_rel, occlusion) -> Record:
    """The record of a plan's crop, in crop pixels."""
    return Record(
        id=plan.id,
        image=image_name(plan.split, plan.id),
        # the same rotation with the angles in their ranges ([0, 2 pi), (-pi, pi]): an
        # annotated azimuth of 370 degrees is 10, and records hold at most 2 pi
        azimuth=_wrapped(plan.pose.azimuth, "0,2pi"),
        elevation=plan.pose.elevation,
        theta=_wrapped(plan.pose.theta, "-pi,pi"),
        distance=plan.pose.distance,
        principal=window.principal_crop,
        focal=window.crop_focal(plan.pose.focal),
        viewport=plan.pose.viewport,
        cad_index=plan.cad_index,
        box=tuple(float(v) for v in window.box_to_crop(plan.bbox)),
        object_mask=object_rel,
        occluder_mask=occluder_rel,
        occlusion=occlusion,
        level=plan.level,
        keypoints=_crop_keypoints(plan, window),
        extra=extra,
    )


def _wrapped(angle: float, wrap: str) -> float:
    """``angle`` (radians) wrapped as :func:`nemopose.geometry.wrap_angle` does."""
    import torch

    from ...geometry import wrap_angle

    return float(wrap_angle(torch.tensor(float(angle), dtype=torch.float64), wrap))


def _box_fraction(mask: np.ndarray, bbox) -> float:
    """Fraction of the pixels inside ``bbox`` (clipped to the image) where ``mask`` is set.

    ``bbox`` is an annotated ``[x1, y1, x2, y2]`` in MATLAB's 1-based pixels, inclusive:
    the 0-based column ``j`` is inside when ``x1 <= j + 1 <= x2`` (rows alike).
    """
    h, w = mask.shape
    x1, y1, x2, y2 = bbox
    c0, r0 = max(math.ceil(x1) - 1, 0), max(math.ceil(y1) - 1, 0)
    c1, r1 = min(math.floor(x2), w), min(math.floor(y2), h)
    if c1 <= c0 or r1 <= r0:
        return 0.0
    return float(mask[r0:r1, c0:c1].mean())


# -- the pool ----------------------------------------------------------------------------


def _run_task(task):
    return task.run()


def _init_worker() -> None:
    # Workers decode and resize images; keep each to one thread so N workers use N cores.
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass


class _Runner:
    """Runs tasks in this process (``workers == 1``) or in a spawn pool made on first use."""

    def __init__(self, workers: int):
        self.workers = int(workers)
        self.pool = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.pool is not None:
            if exc[0] is not None:
                self.pool.terminate()  # an error (strict mode, Ctrl-C): do not wait for queued tasks
            else:
                self.pool.close()
            self.pool.join()
        return False

    def map(self, tasks: list, chunksize: int = 1):
        if self.workers == 1 or len(tasks) <= 1:
            for task in tasks:
                yield task.run()
            return
        if self.pool is None:
            import multiprocessing as mp

            # spawn: safe with the thread pools of torch / numba in the parent.
            self.pool = mp.get_context("spawn").Pool(self.workers, initializer=_init_worker)
        yield from self.pool.imap_unordered(_run_task, tasks, chunksize=chunksize)


# -- the output folder -------------------------------------------------------------------


def _check_out(out: Path, kind: str) -> None:
    """``out`` must be new, empty, or an earlier ``nemopose prepare <kind>`` run."""
    marker = out / _MARKER
    if marker.is_file():
        try:
            previous = json.loads(marker.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise PrepareError(marker, f"unreadable ({err}); use a new --out folder") from None
        if not isinstance(previous, dict) or previous.get("kind") != kind:
            got = previous.get("kind") if isinstance(previous, dict) else None
            raise PrepareError(
                marker, f"this folder was prepared from {got!r}, not {kind!r}; use a new --out folder", "kind"
            )
        return
    if out.exists() and (not out.is_dir() or any(p.name != LOCK_FILE for p in out.iterdir())):
        raise PrepareError(out, f"not empty and not made by 'nemopose prepare {kind}'; choose a new or empty folder")
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(marker, json.dumps({"kind": kind}, indent=2) + "\n")


def _derived_splits(splits) -> set[str]:
    """The splits a category with ``splits`` ends up with: the viewpoint splits follow
    ``train`` and ``test``."""
    made = set(splits)
    made |= {"train_seen"} if "train" in made else set()
    made |= {"test_seen", "test_unseen"} if "test" in made else set()
    return made


def _check_earlier_run(out: Path, categories: Sequence[CategoryPlan], created: dict) -> dict:
    """Compare this run with what an earlier run into ``out`` made of the same categories.

    A category whose earlier splits this run would not make (PASCAL3D+'s occluded
    test_L1..L3 when ``--occluded-root`` is left out of a resumed run) is refused: the
    manifest would drop them silently. Other settings are allowed (a deliberate
    re-preparation), with a warning naming the first change, since every crop of that
    category is made again.

    Returns:
        ``manifest.created["by_category"]`` for this run: per category the ``source``
        and ``settings`` it was prepared with (earlier runs' entries of categories this
        run does not redo kept).
    """

    def setup(source, settings) -> dict:
        return {"source": source, "settings": {k: v for k, v in (settings or {}).items() if k != "categories"}}

    mine = setup(created.get("source"), created.get("settings"))
    earlier: dict = {}
    previous = None
    if (out / "manifest.json").is_file():
        try:
            previous = read_manifest(out)
        except PreparedFormatError:
            previous = None  # rewritten below
    if previous is not None:
        earlier = previous.created.get("by_category")
        if not isinstance(earlier, dict):  # a manifest that prepare did not write (e.g. synth's): no provenance
            earlier = {}
        for spec in categories:
            info = previous.categories.get(spec.name)
            if info is None:
                continue
            lost = sorted(set(info.splits) - _derived_splits(spec.splits))
            if lost:
                raise PrepareError(
                    out / "manifest.json",
                    f"an earlier run prepared {spec.name}'s splits {', '.join(lost)}, which this run would not make "
                    "(PASCAL3D+'s occluded splits come from --occluded-root); give that run's options again (they are "
                    "in the manifest's 'created' field), or use another --out",
                    f"categories.{spec.name}.splits",
                )
            before = earlier.get(spec.name)
            changed = (
                first_difference(_outputs_setup(before), _outputs_setup(mine)) if isinstance(before, dict) else None
            )
            if changed:
                name, there, now = changed
                log.warning(
                    "%s was prepared with %s %r before and is prepared again with %r: what depends on it is made again",
                    spec.name,
                    name,
                    there,
                    now,
                )
    provenance = {k: v for k, v in earlier.items() if isinstance(v, dict)}
    provenance.update({spec.name: mine for spec in categories})
    return provenance


def _outputs_setup(setup: dict) -> dict:
    """A category's ``{"source", "settings"}`` without what leaves its outputs alone
    (``--strict`` only stops at the first problem)."""
    settings = {k: v for k, v in (setup.get("settings") or {}).items() if k != "strict"}
    return {**setup, "settings": settings}


def _remove_stale_temporaries(folder: Path) -> None:
    """Remove ``.<name>.<random>.tmp`` files that a killed run left (see ``atomic_write_bytes``)."""
    if not folder.is_dir():
        return
    for path in folder.rglob(".*.tmp"):
        if path.is_file():
            path.unlink()


def _earlier_problem_lines(path: Path, redone: set) -> list[str]:
    if not path.is_file():
        return []
    kept = []
    for text in path.read_text(encoding="utf-8").splitlines():
        try:
            entry = json.loads(text)
        except json.JSONDecodeError:
            continue
        if isinstance(entry, dict) and entry.get("category") not in redone:
            kept.append(text + "\n")
    return kept


# -- summary ---------------------------------------------------------------------------


def _empty_split() -> dict:
    return {"kept": 0, "skipped": {}, "fallbacks": {}, "ignored": {}}


def _build_summary(categories, records, problems, ignored, fallbacks) -> dict:
    summary: dict = {}
    for spec in categories:
        summary[spec.name] = {s: _empty_split() for s in spec.splits}
        for split, items in records[spec.name].items():
            summary[spec.name].setdefault(split, _empty_split())["kept"] = len(items)

    def entry(category, split):
        return summary.setdefault(category, {}).setdefault(split, _empty_split())

    for (category, split, reason), n in Counter((p.category, p.split, p.reason) for p in problems).items():
        entry(category, split)["skipped"][reason] = n
    for (category, split, what), n in Counter(ignored).items():
        entry(category, split)["ignored"][what] = n
    for (category, split, what), n in fallbacks.items():
        entry(category, split)["fallbacks"][what] = n
    for splits in summary.values():
        for item in splits.values():
            for key in ("skipped", "fallbacks", "ignored"):
                item[key] = dict(sorted(item[key].items()))
    return summary


def format_summary(summary: dict) -> str:
    """One line per category and split: kept, skipped by reason, fallbacks, ignored."""
    lines = []
    for category in sorted(summary):
        for split in sorted(summary[category]):
            item = summary[category][split]
            parts = [f"{item.get('kept', 0)} kept"]
            for key, label in (("skipped", "skipped"), ("fallbacks", "fallbacks"), ("ignored", "ignored")):
                counts = item.get(key) or {}
                if counts:
                    total = sum(counts.values())
                    detail = ", ".join(f"{k} {v}" for k, v in counts.items())
                    parts.append(f"{label} {total} ({detail})")
            lines.append(f"{category}/{split}: " + "; ".join(parts))
    return "\n".join(lines)


# -- the driver ------------------------------------------------------------------------


def run_preparation(
    *,
    kind: str,
    out,
    categories: Sequence[CategoryPlan],
    tasks: Sequence,
    created: dict,
    options: PrepareOptions | None = None,
    problems: Sequence[Problem] = (),
    ignored: Sequence[tuple[str, str, str]] = (),
) -> PrepareResult:
    """Run both phases and write the prepared dataset (see the module docstring).

    Args:
        kind: source dataset name (``pascal3d``, ``objectnet3d``); a folder holds one kind.
        out: output folder (new, empty, or an earlier run of the same kind to resume).
        categories: what to prepare.
        tasks: plan tasks, objects with ``run() -> PlanBatch`` (picklable).
        created: provenance for ``manifest.created`` (root, settings).
        options: the :class:`~nemopose.prepare_options.PrepareOptions` (``workers``: processes,
            default ``min(4, CPUs)``, 1: in this process; ``strict``: raise
            :class:`PrepareError` at the first problem; the mesh sizes, the JPEG quality,
            progress bars). Their ``crop_size`` is the converters' business: the
            categories carry theirs.
        problems: problems found before planning (e.g. missing occlusion lists).
        ignored: ``(category, split, what)`` items left out before planning.
    Returns:
        :class:`PrepareResult`.
    """
    options = options if options is not None else PrepareOptions()
    workers = options.workers or default_workers()
    if workers < 1:
        raise ValueError(f"workers must be >= 1; got {workers}")
    out = Path(out)
    problems = list(problems)
    for spec in categories:  # folder names: a class "../x" (from a dataset's class list) would write out of ``out``
        bad = next((n for n in (spec.name, *spec.splits) if name_problem(n)), None)
        if bad is not None:
            raise PrepareError(out, f"cannot prepare category {spec.name!r}: {name_problem(bad)}")
    if options.strict and problems:
        raise problems[0].error()
    with FolderLock.acquire(out, what=f"nemopose prepare {kind}"):  # one writer per folder, for the whole run
        return _prepare_into(kind, out, categories, tasks, created, options, workers, problems, list(ignored))


def _prepare_into(kind, out: Path, categories, tasks, created, options, workers, problems, ignored) -> PrepareResult:
    """:func:`run_preparation` once the folder is locked."""
    _check_out(out, kind)
    provenance = _check_earlier_run(out, categories, created)
    for spec in categories:
        _remove_stale_temporaries(out / spec.name)
    mesh_counts = {
        spec.name: write_meshes(out, spec.name, spec.cad_models, options.cad_vertices, options.cuboid_vertices)
        for spec in categories
    }
    for spec in categories:
        if spec.keypoints is not None:
            from ..keypoints import write_category_keypoints

            write_category_keypoints(out, spec.name, spec.keypoints)
    with _Runner(workers) as runner:
        plans, ignored = _plan_all(runner, tasks, options, problems, ignored)
        crop_sizes, records, fallbacks = _crop_all(runner, plans, categories, out, options, problems)

    split_records = {spec.name: _split_records(spec, records[spec.name]) for spec in categories}
    summary = _build_summary(
        [replace(spec, splits=tuple(split_records[spec.name])) for spec in categories],
        split_records,
        problems,
        ignored,
        fallbacks,
    )
    for spec in categories:
        for split, items in split_records[spec.name].items():
            write_records(records_path(out, spec.name, split), items)
    problems.sort(key=lambda p: (p.category, p.split, p.reason, p.path, p.id or ""))
    _write_problems(out, categories, problems)
    infos = {
        spec.name: CategoryInfo(
            crop_size=tuple(int(v) for v in crop_sizes[spec.name]),
            num_subtypes=len(spec.cad_models),
            meshes=mesh_counts[spec.name],
            splits={split: len(items) for split, items in split_records[spec.name].items()},
        )
        for spec in categories
    }
    created = {**created, "by_category": provenance, "tool": f"nemopose prepare {kind}"}
    manifest = _write_manifest(out, infos, created, summary, problems)
    return PrepareResult(out=out, manifest=manifest, summary=summary, problems=tuple(problems))


def _plan_all(runner: "_Runner", tasks: Sequence, options: PrepareOptions, problems: list, ignored: list):
    """Phase 1: run every plan task; returns ``(plans, ignored)`` and adds to ``problems``
    (with ``strict``: raises the first)."""
    from tqdm import tqdm

    plans: list[CropPlan] = []
    bar = tqdm(total=len(tasks), desc="annotations", unit="file", disable=not options.progress)
    chunksize = max(1, min(32, len(tasks) // (4 * runner.workers) or 1))
    for batch in runner.map(list(tasks), chunksize=chunksize):
        if options.strict and batch.problems:
            raise batch.problems[0].error()
        plans.extend(batch.plans)
        problems.extend(batch.problems)
        ignored.extend(batch.ignored)
        bar.update(1)
    bar.close()
    return plans, ignored


def _crop_all(runner: "_Runner", plans: list, categories: Sequence[CategoryPlan], out: Path, options, problems: list):
    """Phase 2: the crop size of every category, then one crop job per source image.

    Returns:
        ``(crop_sizes, records, fallbacks)``: category -> ``(H, W)``; category -> split ->
        ``[(order, record JSON)]`` (in completion order); ``(category, split, note)`` ->
        count. Problems are added to ``problems`` (with ``strict``: the first is raised).
    """
    from tqdm import tqdm

    crop_sizes = {}
    for spec in categories:
        crop_sizes[spec.name] = spec.crop_size or auto_crop_size(
            p for p in plans if p.category == spec.name and p.split in ("train", "test")
        )
    by_source: dict[str, list[CropPlan]] = defaultdict(list)
    for p in plans:
        by_source[p.source_image].append(replace(p, crop_size=crop_sizes[p.category]))
    jobs = [ImageJob(src, tuple(items), str(out), options.jpeg_quality) for src, items in sorted(by_source.items())]
    order = {p.key: p.order for p in plans}
    records: dict = {spec.name: defaultdict(list) for spec in categories}
    fallbacks: Counter = Counter()
    bar = tqdm(total=len(jobs), desc="images", unit="img", disable=not options.progress)
    for outcomes in runner.map(jobs, chunksize=1 if len(jobs) < 64 * runner.workers else 4):
        for o in outcomes:
            if o.problem is not None:
                if options.strict:
                    raise o.problem.error()
                problems.append(o.problem)
                continue
            category, split, _ = o.key
            records[category][split].append((order[o.key], o.record))
            for note in o.notes:
                fallbacks[(category, split, note)] += 1
        bar.update(1)
    bar.close()
    return crop_sizes, records, fallbacks


def _split_records(spec: CategoryPlan, records: dict) -> dict:
    """A category's records per split, sorted by list order, with the viewpoint splits
    (``train_seen``, ``test_seen``, ``test_unseen``) derived from ``train`` and ``test``."""
    by_split = {}
    for split in spec.splits:
        items = sorted(records.get(split, []), key=lambda t: t[0])
        by_split[split] = [Record.from_json(r, f"<{spec.name}/{split}>") for _, r in items]
    if "train" in by_split:
        by_split["train_seen"], _ = split_seen_unseen(by_split["train"])
    if "test" in by_split:
        by_split["test_seen"], by_split["test_unseen"] = split_seen_unseen(by_split["test"])
    return by_split


def _write_problems(out: Path, categories: Sequence[CategoryPlan], problems: Sequence[Problem]) -> None:
    """``prepare_problems.jsonl``: this run's problems, after the lines of earlier runs
    about categories this run did not redo."""
    lines = [json.dumps(p.to_json(), sort_keys=True) + "\n" for p in problems]
    lines = _earlier_problem_lines(out / _PROBLEMS_FILE, {spec.name for spec in categories} | {"*"}) + lines
    atomic_write_text(out / _PROBLEMS_FILE, "".join(lines))


def _write_manifest(out: Path, infos: dict, created: dict, summary: dict, problems: Sequence[Problem]) -> Manifest:
    """Write the manifest (last): this run's categories and provenance (``created`` with
    the version, date, summary and problem examples added), merged with the categories
    of earlier runs into ``out`` that this run did not redo."""
    from ... import __version__

    examples: dict = defaultdict(list)
    for p in problems:
        if len(examples[p.reason]) < 10:
            examples[p.reason].append(p.to_json())
    created = dict(created)
    created.update(
        {
            "nemopose_version": __version__,
            "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "summary": summary,
            "problem_examples": dict(examples),
            "problems_file": _PROBLEMS_FILE,
        }
    )
    manifest = Manifest(categories=infos, created=created)
    if (out / "manifest.json").is_file():
        try:
            previous = read_manifest(out)
        except PreparedFormatError:
            previous = None
        if previous is not None:
            merged = {k: v for k, v in previous.categories.items() if k not in infos}
            merged.update(infos)
            old_summary = (
                previous.created.get("summary", {}) if isinstance(previous.created.get("summary"), dict) else {}
            )
            created["summary"] = {**{k: v for k, v in old_summary.items() if k in merged}, **summary}
            manifest = Manifest(categories=merged, created=created)
    write_manifest(out, manifest)
    return manifest
