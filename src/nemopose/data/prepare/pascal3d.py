"""``nemopose prepare pascal3d``: PASCAL3D+ release 1.1 (and OccludedPASCAL3D+) -> prepared format.

The preparation the published NeMo numbers use (the paper's release):

* only the ImageNet subset: ``Image_sets/<cls>_imagenet_train.txt`` -> ``train``,
  ``..._val.txt`` -> ``test``; only object 0 of each image;
* scale by ``rate = distance / 5``; crop a fixed per-class size centred on the principal
  point, zero-padded (:mod:`nemopose.data.crop`); angles degrees -> radians;
* meshes: ``cad`` (each subtype decimated to about 1700 vertices, as the paper did),
  ``multi_cuboid`` and ``single_cuboid`` fitted to the undecimated CAD models;
* with OccludedPASCAL3D+: ``test_L1..test_L3`` from ``FGL1_BGL1..FGL3_BGL3``, the same
  crop applied to the occluded image and to the occluder / object masks, the pose of
  the original annotation of the same id;
* the unseen-pose splits ``train_seen``, ``test_seen``, ``test_unseen`` from the azimuth bins;
* keypoints: each record keeps its object's ``anchors`` (the annotated 2D keypoints with a
  location, mapped into the crop like the image; visible where ``status`` is 1 and the crop
  holds the point), and ``CAD/<cls>.mat``'s 3D keypoints of every subtype go to
  ``<cls>/keypoints.json`` (:func:`load_pascal_cad_keypoints`).

Objects with ``distance == 0`` have only a coarse viewpoint. As in the published
preparation they are kept (``coarse_fallback``, the default): the coarse azimuth /
elevation are used, theta 0, the scale fallback ``224 / min(box side)``, the principal
point at the box centre, and the record's camera is the distance-5 camera the
normalisation aims at (a focal or viewport of 0, which only the fine fit needs, takes
its default). With ``coarse_fallback=False`` they are skipped (``coarse_only``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from ...prepare_options import PrepareOptions
from ..crop import REFERENCE_DISTANCE, resize_rate
from .annotation import AnnotationError, read_annotation
from .common import (
    CategoryPlan,
    CropPlan,
    PlanBatch,
    PrepareError,
    PrepareResult,
    Problem,
    Skip,
    SourcePose,
    check_object,
    check_source_layout,
    load_cad_folder,
    read_id_list,
    run_preparation,
    unknown_name_hint,
    valid_id,
)
from .occluded import OCCLUSION_LEVELS, is_plain_file_name, occluded_folder, read_occluded_list

__all__ = [
    "PASCAL3D_CLASSES",
    "PASCAL3D_CROP_SIZES",
    "PASCAL3D_SUBTYPES",
    "PASCAL3D_VIEWPORT",
    "pascal_pose",
    "load_pascal_cad",
    "load_pascal_cad_keypoints",
    "load_cad_keypoints",
    "anchor_keypoints",
    "PascalTask",
    "prepare_pascal3d",
]

PASCAL3D_CLASSES = (
    "aeroplane", "bicycle", "boat", "bottle", "bus", "car",
    "chair", "diningtable", "motorbike", "sofa", "train", "tvmonitor",
)  # fmt: skip
#: Crop sizes (H, W) of the published preparation (multiples of 32).
PASCAL3D_CROP_SIZES = {
    "car": (256, 672),
    "aeroplane": (320, 1024),
    "bicycle": (608, 608),
    "boat": (480, 1120),
    "bottle": (512, 736),
    "bus": (320, 800),
    "chair": (544, 384),
    "diningtable": (320, 800),
    "motorbike": (512, 512),
    "sofa": (352, 736),
    "train": (256, 608),
    "tvmonitor": (480, 480),
}
#: CAD subtypes per class in the release (informative; the models found are used).
PASCAL3D_SUBTYPES = {
    "aeroplane": 8, "bicycle": 6, "boat": 6, "bottle": 8, "bus": 6, "car": 10,
    "chair": 10, "diningtable": 6, "motorbike": 5, "sofa": 6, "train": 4, "tvmonitor": 4,
}  # fmt: skip
PASCAL3D_VIEWPORT = 3000.0


def pascal_pose(obj, path, bbox, coarse_fallback: bool = True) -> tuple[SourcePose, tuple[str, ...], dict]:
    """Resolve a PASCAL3D+ viewpoint (degrees) into a :class:`SourcePose` (radians).

    Required: ``azimuth``, ``elevation``, ``distance``, ``px``, ``py``. Defaults, each
    reported in the returned fallbacks: ``theta`` 0, ``focal`` 1, ``viewport`` 3000.
    ``distance == 0`` (coarse only) takes the coarse viewpoint, or is skipped when
    ``coarse_fallback`` is False (see the module docstring).

    Args:
        obj: the :class:`~nemopose.data.prepare.annotation.ObjectAnnotation`.
        path: its annotation file (for messages).
        bbox: ``(x1, y1, x2, y2)`` (for the coarse fallback).
    Returns:
        ``(pose, fallbacks, extra record keys)``.
    Raises:
        Skip: ``missing_viewpoint``, ``missing_field`` or ``coarse_only``.
    """
    if not obj.has_viewpoint:
        raise Skip("missing_viewpoint", path, "the viewpoint is empty", obj.field_name("viewpoint"))
    vp = obj.viewpoint
    fallbacks: list[str] = []
    distance = _required(obj, path, "distance")
    focal = _optional(vp, "focal", 1.0, fallbacks)
    viewport = _optional(vp, "viewport", PASCAL3D_VIEWPORT, fallbacks)
    if distance <= 0:
        if not coarse_fallback:
            raise Skip(
                "coarse_only",
                path,
                f"distance is {distance}: only the coarse viewpoint is annotated",
                obj.field_name("viewpoint.distance"),
            )
        return _coarse_pose(obj, path, bbox, focal, viewport, fallbacks)
    if focal <= 0 or viewport <= 0:
        bad = "focal" if focal <= 0 else "viewport"
        raise Skip(
            "missing_field",
            path,
            f"viewpoint.{bad} must be positive; got {vp.get(bad)}",
            obj.field_name(f"viewpoint.{bad}"),
        )
    azimuth = _required(obj, path, "azimuth")
    elevation = _required(obj, path, "elevation")
    px, py = _required(obj, path, "px"), _required(obj, path, "py")
    theta = _optional(vp, "theta", 0.0, fallbacks)
    pose = SourcePose(
        azimuth=math.radians(azimuth),
        elevation=math.radians(elevation),
        theta=math.radians(theta),
        distance=distance,
        focal=focal,
        viewport=viewport,
        principal=(px, py),
        rate=resize_rate(distance),
    )
    return pose, tuple(fallbacks), {}


def _required(obj, path, name: str):
    """The viewpoint field ``name``, or :class:`Skip` ``missing_field`` when it is empty."""
    value = obj.viewpoint.get(name)
    if value is None:
        raise Skip("missing_field", path, f"viewpoint.{name} is empty", obj.field_name(f"viewpoint.{name}"))
    return value


def _optional(vp: dict, name: str, default, fallbacks: list):
    """The viewpoint field ``name``, or ``default`` (noted in ``fallbacks``) when it is empty."""
    value = vp.get(name)
    if value is None:
        fallbacks.append(name)
        return default
    return value


def _coarse_pose(obj, path, bbox, focal, viewport, fallbacks: list) -> tuple[SourcePose, tuple[str, ...], dict]:
    """The pose of a ``distance == 0`` object from its coarse viewpoint (see the module
    docstring): scale ``224 / min(box side)``, principal point at the box centre."""
    # only the coarse fields are valid here, so a focal or viewport of 0 is no error
    if focal <= 0:
        focal = 1.0
        fallbacks.append("focal")
    if viewport <= 0:
        viewport = PASCAL3D_VIEWPORT
        fallbacks.append("viewport")
    azimuth = _required(obj, path, "azimuth_coarse")
    elevation = _required(obj, path, "elevation_coarse")
    rate = resize_rate(0.0, bbox)
    x1, y1, x2, y2 = bbox
    # No continuous fit: the crop's camera is the distance-5 camera the box
    # normalisation aims at, i.e. crop focal = annotated focal (rate cancels).
    pose = SourcePose(
        azimuth=math.radians(azimuth),
        elevation=math.radians(elevation),
        theta=0.0,
        distance=REFERENCE_DISTANCE,
        focal=focal / rate,
        viewport=viewport,
        principal=((x1 + x2) / 2.0, (y1 + y2) / 2.0),
        rate=rate,
    )
    return pose, tuple(fallbacks) + ("coarse_viewpoint",), {"pose_source": "coarse"}


def load_pascal_cad(root, category: str) -> list:
    """The CAD subtypes of a class: ``CAD/<cls>/NN.off``, else ``CAD/<cls>.mat``."""
    from ...mesh import MeshFormatError, read_pascal_cad_mat

    cad = Path(root) / "CAD"
    folder = cad / category
    if folder.is_dir() and any(p.suffix.lower() == ".off" for p in folder.iterdir()):
        return load_cad_folder(folder)
    mat = cad / f"{category}.mat"
    if mat.is_file():
        try:
            models = read_pascal_cad_mat(mat)
        except MeshFormatError as err:
            raise PrepareError(mat, f"cannot read the CAD models: {err}") from None
        if not models:
            raise PrepareError(mat, "holds no CAD models")
        return models
    raise PrepareError(folder, f"no CAD models for {category!r}: expected {folder}/01.off, ... or {mat}")


def load_pascal_cad_keypoints(root, category: str, num_models: int):
    """The 3D keypoints of the class's CAD subtypes from ``CAD/<cls>.mat``
    (:func:`load_cad_keypoints`)."""
    return load_cad_keypoints(Path(root) / "CAD" / f"{category}.mat", num_models)


def load_cad_keypoints(mat: Path, num_models: int):
    """The 3D keypoints of the CAD models in a ``.mat`` file of the PASCAL3D+ layout
    (:func:`nemopose.mesh.read_pascal_cad_keypoints`), as a
    :class:`~nemopose.data.keypoints.CategoryKeypoints`; None when there is no such file,
    it names no keypoints, or it holds another number of models than the ``num_models``
    prepared (from the ``.off`` files; a warning says so)."""
    import logging

    from ...mesh import MeshFormatError, read_pascal_cad_keypoints
    from ..keypoints import CategoryKeypoints

    if not mat.is_file():
        return None
    try:
        names, per_subtype = read_pascal_cad_keypoints(mat)
    except MeshFormatError as err:
        raise PrepareError(mat, f"cannot read the CAD keypoints: {err}") from None
    if not names:
        return None
    if len(per_subtype) != num_models:
        logging.getLogger(__name__).warning(
            "%s holds %d CAD models but %d were prepared: its 3D keypoints are left out",
            mat,
            len(per_subtype),
            num_models,
        )
        return None
    return CategoryKeypoints(names=names, points={k + 1: pts for k, pts in enumerate(per_subtype)})


def anchor_keypoints(obj) -> tuple | None:
    """An object's annotated 2D keypoints for :class:`~.common.CropPlan`: ``(name, x, y,
    visible)`` in original pixels for each anchor with a location (``visible``: status 1);
    None when the object has no anchors."""
    if obj.anchors is None:
        return None
    return tuple((name, loc[0], loc[1], status == 1) for name, loc, status in obj.anchors if loc is not None)


@dataclass(frozen=True)
class PascalTask:
    """Plan one listed PASCAL3D+ image (object 0), for ``test``/``train`` or an occluded copy.

    Attributes:
        root: the PASCAL3D+ root; category, split, id, order: where the record goes.
        num_subtypes: CAD models found for the class.
        coarse_fallback: keep ``distance == 0`` objects (see :func:`pascal_pose`).
        occluded_image, occlusion_file, level: the OccludedPASCAL3D+ image, its ``.npz``
            and the level, for ``test_L<k>``; None / 0 otherwise.
    """

    root: str
    category: str
    split: str
    id: str
    order: tuple
    num_subtypes: int
    coarse_fallback: bool = True
    occluded_image: str | None = None
    occlusion_file: str | None = None
    level: int = 0
    occluded_root: str | None = None

    def run(self) -> PlanBatch:
        try:
            return PlanBatch(plans=[self._plan()])
        except Skip as skip:
            return PlanBatch(problems=[skip.problem(self.category, self.split, self.id)])

    def _plan(self) -> CropPlan:
        root = Path(self.root)
        folder = f"{self.category}_imagenet"
        annotation = root / "Annotations" / folder / f"{self.id}.mat"
        if not valid_id(self.id):
            raise Skip("bad_id", root / "Image_sets", f"image id {self.id!r} is not a safe file name")
        if self.occlusion_file is not None and not Path(self.occlusion_file).is_file():
            raise Skip("missing_occlusion_annotation", self.occlusion_file, "the .npz file does not exist")
        if not annotation.is_file():
            raise Skip("missing_annotation", annotation, "annotation file does not exist")
        try:
            ann = read_annotation(annotation)
        except AnnotationError as err:
            raise Skip("bad_annotation", annotation, err.reason_message, err.field) from None
        if not ann.objects:
            raise Skip("no_objects", annotation, "record.objects is empty", "record.objects")
        obj = ann.objects[0]  # the published preparation uses object 0 only
        if obj.error is None and obj.class_name is not None and obj.class_name != self.category:
            raise Skip(
                "other_class",
                annotation,
                f"object 0 is a {obj.class_name!r}, not a {self.category!r}",
                obj.field_name("class"),
            )
        bbox, cad_index = check_object(obj, annotation, self.num_subtypes)
        pose, fallbacks, extra = pascal_pose(obj, annotation, bbox, self.coarse_fallback)
        if self.occluded_image is not None:
            image = Path(self.occluded_image)
            source_rel = _relative(image, Path(self.occluded_root) if self.occluded_root else image.parent)
            extra["occlusion_annotation"] = _relative(
                Path(self.occlusion_file), Path(self.occluded_root) if self.occluded_root else image.parent
            )
        else:
            image = root / "Images" / folder / f"{self.id}.JPEG"
            # record.filename must be a plain file name of Images/<folder> (a path would read outside the dataset)
            named = bool(ann.filename) and is_plain_file_name(ann.filename)
            if not image.is_file() and named and (root / "Images" / folder / ann.filename).is_file():
                image = root / "Images" / folder / ann.filename
            source_rel = _relative(image, root)
        extra.update(
            {
                "dataset": "pascal3d" if self.level == 0 else "occluded_pascal3d",
                "source_image": source_rel,
                "annotation": _relative(annotation, root),
                "object_index": obj.index,
                "truncated": obj.truncated,
                "occluded": obj.occluded,
                "difficult": obj.difficult,
            }
        )
        return CropPlan(
            category=self.category,
            split=self.split,
            id=self.id,
            order=self.order,
            source_image=str(image),
            pose=pose,
            bbox=bbox,
            cad_index=cad_index,
            level=self.level,
            extra=extra,
            fallbacks=fallbacks,
            occlusion_file=self.occlusion_file,
            expected_size=ann.image_size,
            keypoints=anchor_keypoints(obj),
        )


def _relative(path: Path, root: Path) -> str:
    try:
        return path.relative_to(root).as_posix()
    except ValueError:
        return str(path)


def _list_ids(path: Path) -> tuple[list[str], int]:
    """Ids of a list file, first occurrence kept; and how many repeats were dropped."""
    seen, ids = set(), []
    for rid in read_id_list(path):
        if rid not in seen:
            seen.add(rid)
            ids.append(rid)
    return ids, sum(1 for _ in read_id_list(path)) - len(ids)


def prepare_pascal3d(
    root,
    out,
    categories=None,
    *,
    occluded_root=None,
    coarse_fallback: bool = True,
    options: PrepareOptions | None = None,
    **settings,
) -> PrepareResult:
    """Prepare PASCAL3D+ (ImageNet subset), optionally with OccludedPASCAL3D+.

    Args:
        root: ``PASCAL3D+_release1.1`` (holding ``Annotations``, ``Images``,
            ``Image_sets``, ``CAD``).
        out: output folder (new, empty, or an earlier run to resume / extend).
        categories: class names (default: the 12 PASCAL3D+ classes).
        occluded_root: the OccludedPASCAL3D+ folder (``images``, ``annotations``,
            ``lists``); adds ``test_L1..test_L3``.
        coarse_fallback: keep ``distance == 0`` objects with their coarse viewpoint.
        options: the :class:`~nemopose.prepare_options.PrepareOptions` of every
            preparation (workers, strict, crop size, mesh sizes, JPEG quality, progress);
            ``crop_size`` ``(H, W)`` is used for every class instead of the published
            sizes (classes without a published size get
            :func:`~nemopose.data.prepare.common.auto_crop_size`).
        settings: fields of ``options`` given as keywords (``workers=8, strict=True``).
    Raises:
        PrepareError: a missing folder or list, unreadable CAD models, an output folder
            holding something else, or (strict) any skipped item.
    """
    options = PrepareOptions.of(options, **settings)
    root = Path(root)
    check_source_layout(root, "PASCAL3D+", "--root")
    names = tuple(categories) if categories else PASCAL3D_CLASSES
    if len(set(names)) != len(names):
        raise ValueError(f"categories repeat a name: {list(names)}")
    occ_root = Path(occluded_root) if occluded_root is not None else None
    if occ_root is not None:
        check_source_layout(occ_root, "OccludedPASCAL3D+", "--occluded-root")

    specs, tasks, early_problems, ignored = [], [], [], []
    for category in names:
        models = _pascal_models(root, category)
        splits = ["train", "test"]
        tasks.extend(_listed_tasks(root, category, len(models), coarse_fallback, ignored))
        if occ_root is not None:
            for level in sorted(OCCLUSION_LEVELS):
                splits.append(f"test_L{level}")
                level_tasks = _occluded_tasks(
                    root, occ_root, category, level, len(models), coarse_fallback, early_problems, ignored
                )
                tasks.extend(level_tasks)
        size = options.crop_size if options.crop_size is not None else PASCAL3D_CROP_SIZES.get(category)
        keypoints = load_pascal_cad_keypoints(root, category, len(models))
        specs.append(CategoryPlan(category, tuple(models), tuple(splits), tuple(size) if size else None, keypoints))

    settings = {"categories": list(names), "coarse_fallback": coarse_fallback, **options.manifest_settings()}
    source = {
        "dataset": "PASCAL3D+",
        "root": str(root.resolve()),
        "occluded_root": str(occ_root.resolve()) if occ_root else None,
    }
    created = {"source": source, "settings": settings}
    return run_preparation(
        kind="pascal3d", out=out, categories=specs, tasks=tasks, created=created, options=options,
        problems=early_problems, ignored=ignored,
    )  # fmt: skip


def _image_lists(root: Path, category: str) -> dict[str, Path]:
    """``{"train": <cls>_imagenet_train.txt, "test": <cls>_imagenet_val.txt}``."""
    lists = (("train", "train"), ("test", "val"))
    return {split: root / "Image_sets" / f"{category}_imagenet_{name}.txt" for split, name in lists}


def _pascal_models(root: Path, category: str) -> list:
    """A class's CAD models, after checking that its image lists exist (PrepareError
    naming the list, and a close class name for a misspelt one)."""
    for path in _image_lists(root, category).values():
        if not path.is_file():
            known = ""
            if category not in PASCAL3D_CLASSES:
                hint = unknown_name_hint(category, PASCAL3D_CLASSES)
                known = f" ({category!r} is not a PASCAL3D+ class{hint}: {', '.join(PASCAL3D_CLASSES)})"
            raise PrepareError(path, f"image list does not exist{known}")
    return load_pascal_cad(root, category)


def _listed_tasks(root: Path, category: str, num_subtypes: int, coarse_fallback: bool, ignored: list) -> list:
    """The plan tasks of a class's ``train`` and ``test`` lists (a repeated id once,
    the repeats added to ``ignored`` as ``repeated_list_line``)."""
    tasks = []
    for split, path in _image_lists(root, category).items():
        ids, repeats = _list_ids(path)
        ignored.extend([(category, split, "repeated_list_line")] * repeats)
        for n, rid in enumerate(ids):
            tasks.append(PascalTask(str(root), category, split, rid, (n,), num_subtypes, coarse_fallback))
    return tasks


def _occluded_tasks(
    root: Path,
    occ_root: Path,
    category: str,
    level: int,
    num_subtypes: int,
    coarse_fallback: bool,
    problems: list,
    ignored: list,
) -> list:
    """The plan tasks of a class's OccludedPASCAL3D+ list of one level (split
    ``test_L<level>``); a missing list is a ``missing_list`` problem, a repeated id is
    ignored as ``repeated_list_line``."""
    folder = occluded_folder(category, level)
    split = f"test_L{level}"
    list_file = occ_root / "lists" / f"{folder}.txt"
    if not list_file.is_file():
        message = "the OccludedPASCAL3D+ list does not exist"
        problems.append(Problem("missing_list", str(list_file), message, None, category, split))
        return []
    seen, tasks = set(), []
    for n, (rid, name) in enumerate(read_occluded_list(list_file)):
        if rid in seen:
            ignored.append((category, split, "repeated_list_line"))
            continue
        seen.add(rid)
        tasks.append(
            PascalTask(
                str(root), category, split, rid, (n,), num_subtypes, coarse_fallback,
                occluded_image=str(occ_root / "images" / folder / name),
                occlusion_file=str(occ_root / "annotations" / folder / f"{rid}.npz"),
                level=level,
                occluded_root=str(occ_root),
            )
        )  # fmt: skip
    return tasks
