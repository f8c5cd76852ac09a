"""``nemopose prepare objectnet3d``: ObjectNet3D -> prepared format.

Layout of the release::

    Images/<id>.JPEG   Annotations/<id>.mat   (one file per image, objects of all classes)
    Image_sets/{train,val,test}.txt, classes.txt   CAD/off/<cls>/NN.off   [CAD/mat/<cls>.mat]

``Image_sets/train.txt`` -> ``train``, ``Image_sets/val.txt`` (or ``--test-list``) ->
``test``. Every listed image is used, occluded and truncated objects included; per image
and class the first usable object of that class (``objects="first"``, id ``<id>``; an
object skipped for its annotation is counted and the next one stands in) or every
object of it (``objects="all"``, id ``<id>_<k>`` with ``k`` the 0-based object index).
Objects of classes not being prepared are counted as ignored.

The viewpoint may lack fields; the documented fallbacks, each counted in the summary:
fine angles -> ``*_coarse``; ``theta`` 0; ``distance`` 5; ``focal`` 1; ``viewport``
2000; principal point at the box centre. An annotated distance of 0 means, as in
PASCAL3D+, that only the coarse viewpoint is valid: the coarse angles, theta 0, distance
5 and the box centre are used (``coarse_viewpoint``), and as in PASCAL3D+ such an object
is scaled to 224 pixels on its box's shorter side (the crop's focal is the annotated one).
Otherwise the crop follows the PASCAL3D+ rule (scale ``distance / 5``, centred on the
principal point). Keypoints, where the release has them: an object's ``anchors`` go into
its record as PASCAL3D+'s do, and the 3D keypoints of ``CAD/mat/<cls>.mat`` (the PASCAL3D+
``.mat`` layout) into ``<cls>/keypoints.json``. ObjectNet3D has
no published crop sizes: they are derived per class from the annotations
(:func:`~nemopose.data.prepare.common.auto_crop_size`) unless ``crop_size`` is given.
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
from .occluded import is_plain_file_name
from .pascal3d import anchor_keypoints, load_cad_keypoints

__all__ = [
    "OBJECTNET3D_CLASSES",
    "OBJECTNET3D_VIEWPORT",
    "OBJECT_MODES",
    "objectnet_pose",
    "ObjectNetTask",
    "prepare_objectnet3d",
]

#: The 18 classes reported for NeMo on ObjectNet3D.
OBJECTNET3D_CLASSES = (
    "bed", "bookshelf", "calculator", "cellphone", "computer", "cabinet", "guitar", "iron", "knife",
    "microwave", "pen", "pot", "rifle", "slipper", "stove", "toilet", "tub", "wheelchair",
)  # fmt: skip
OBJECTNET3D_VIEWPORT = 2000.0
OBJECT_MODES = ("first", "all")


def objectnet_pose(obj, path, bbox) -> tuple[SourcePose, tuple[str, ...], dict]:
    """Resolve an ObjectNet3D viewpoint (degrees) with the documented fallbacks.

    An annotated ``distance`` of 0 means, as in PASCAL3D+, that only the coarse viewpoint
    is valid: the coarse azimuth / elevation are used (the fine ones when the coarse are
    empty), theta 0, distance 5 and the box centre as principal point, and ``fallbacks``
    holds ``coarse_viewpoint`` (``extra``: ``pose_source`` ``coarse``).

    Returns:
        ``(pose, fallbacks, extra)``; ``fallbacks`` names each field that took a default
        (``azimuth``/``elevation`` when the coarse value was used, ``theta``,
        ``distance``, ``focal``, ``viewport``, ``principal``).
    Raises:
        Skip: ``missing_viewpoint``, or ``missing_field`` when neither the fine nor the
            coarse azimuth / elevation is annotated.
    """
    if not obj.has_viewpoint:
        raise Skip("missing_viewpoint", path, "the viewpoint is empty", obj.field_name("viewpoint"))
    vp = obj.viewpoint
    fallbacks = []
    coarse_only = vp.get("distance") is not None and vp["distance"] <= 0

    def angle(name):
        coarse = vp.get(f"{name}_coarse")
        if coarse_only and coarse is not None:
            return coarse
        if vp.get(name) is not None:
            return vp[name]
        if coarse is not None:
            fallbacks.append(name)
            return coarse
        raise Skip(
            "missing_field",
            path,
            f"viewpoint.{name} and viewpoint.{name}_coarse are empty",
            obj.field_name(f"viewpoint.{name}"),
        )

    def positive(name, default):
        value = vp.get(name)
        if value is None or value <= 0:
            fallbacks.append(name)
            return default
        return value

    azimuth, elevation = angle("azimuth"), angle("elevation")
    theta = 0.0 if coarse_only else vp.get("theta")
    if theta is None:
        fallbacks.append("theta")
        theta = 0.0
    distance = positive("distance", REFERENCE_DISTANCE)
    focal = positive("focal", 1.0)
    viewport = positive("viewport", OBJECTNET3D_VIEWPORT)
    if coarse_only or vp.get("px") is None or vp.get("py") is None:
        fallbacks.append("principal")
        x1, y1, x2, y2 = bbox
        principal = ((x1 + x2) / 2.0, (y1 + y2) / 2.0)
    else:
        principal = (vp["px"], vp["py"])
    # without a distance the box sets the scale (as in PASCAL3D+), and the crop's
    # camera is the distance-5 one that scale aims at: crop focal = annotated focal
    rate = resize_rate(0.0, bbox) if coarse_only else resize_rate(distance)
    pose = SourcePose(
        azimuth=math.radians(azimuth),
        elevation=math.radians(elevation),
        theta=math.radians(theta),
        distance=distance,
        focal=focal / rate if coarse_only else focal,
        viewport=viewport,
        principal=principal,
        rate=rate,
    )
    if coarse_only:
        return pose, tuple(fallbacks) + ("coarse_viewpoint",), {"pose_source": "coarse"}
    return pose, tuple(fallbacks), {}


@dataclass(frozen=True)
class ObjectNetTask:
    """Plan the objects of the prepared classes in one listed ObjectNet3D image.

    Attributes:
        root: the ObjectNet3D root; split, id, order: the list entry.
        subtypes: ``(class, number of CAD models)`` of every class being prepared.
        objects: ``first`` or ``all`` (see the module docstring).
    """

    root: str
    split: str
    id: str
    order: int
    subtypes: tuple
    objects: str = "first"

    def run(self) -> PlanBatch:
        batch = PlanBatch()
        root = Path(self.root)
        annotation = root / "Annotations" / f"{self.id}.mat"
        try:
            if not valid_id(self.id):
                raise Skip("bad_id", root / "Image_sets", f"image id {self.id!r} is not a safe file name")
            if not annotation.is_file():
                raise Skip("missing_annotation", annotation, "annotation file does not exist")
            try:
                ann = read_annotation(annotation)
            except AnnotationError as err:
                raise Skip("bad_annotation", annotation, err.reason_message, err.field) from None
            if not ann.objects:
                raise Skip("no_objects", annotation, "record.objects is empty", "record.objects")
        except Skip as skip:
            # The classes of an unreadable image are unknown: counted under "*".
            batch.problems.append(skip.problem("*", self.split, self.id))
            return batch
        image = root / "Images" / f"{self.id}.JPEG"
        # record.filename is a plain file name of Images/ (a path in it would read outside the dataset)
        named = bool(ann.filename) and is_plain_file_name(ann.filename)
        if not image.is_file() and named and (root / "Images" / ann.filename).is_file():
            image = root / "Images" / ann.filename
        subtypes = dict(self.subtypes)
        taken = set()
        for obj in ann.objects:
            category = obj.class_name
            if category is None:
                message = obj.error.reason_message if obj.error is not None else "the class is empty"
                field = obj.error.field if obj.error is not None else obj.field_name("class")
                batch.problems.append(
                    Problem("bad_annotation", str(annotation), message, field, "*", self.split, self.id)
                )
                continue
            if category not in subtypes:
                batch.ignored.append(("*", self.split, "other_class_object"))
                continue
            if self.objects == "first" and category in taken:
                batch.ignored.append((category, self.split, "further_object"))
                continue
            rid = self.id if self.objects == "first" else f"{self.id}_{obj.index}"
            try:
                bbox, cad_index = check_object(obj, annotation, subtypes[category])
                pose, fallbacks, extra = objectnet_pose(obj, annotation, bbox)
            except Skip as skip:
                # counted; with objects="first" the class's next object may stand in
                batch.problems.append(skip.problem(category, self.split, rid))
                continue
            taken.add(category)
            extra.update(
                {
                    "dataset": "objectnet3d",
                    "source_image": image.relative_to(root).as_posix(),
                    "annotation": annotation.relative_to(root).as_posix(),
                    "object_index": obj.index,
                    "truncated": obj.truncated,
                    "occluded": obj.occluded,
                    "difficult": obj.difficult,
                }
            )
            batch.plans.append(
                CropPlan(
                    category=category,
                    split=self.split,
                    id=rid,
                    order=(self.order, obj.index),
                    source_image=str(image),
                    pose=pose,
                    bbox=bbox,
                    cad_index=cad_index,
                    extra=extra,
                    fallbacks=fallbacks,
                    expected_size=ann.image_size,
                    keypoints=anchor_keypoints(obj),
                )
            )
        return batch


def prepare_objectnet3d(
    root,
    out,
    categories=None,
    *,
    objects: str = "first",
    test_list: str = "val",
    options: PrepareOptions | None = None,
    **settings,
) -> PrepareResult:
    """Prepare ObjectNet3D classes (default: the 18 of the NeMo paper).

    Args:
        root: the ObjectNet3D folder (``Annotations``, ``Images``, ``Image_sets``, ``CAD/off``).
        out: output folder (new, empty, or an earlier run to resume / extend).
        categories: class names (default :data:`OBJECTNET3D_CLASSES`).
        objects: ``first`` (one object per image and class) or ``all``.
        test_list: the ``Image_sets/<name>.txt`` used as ``test`` (``val`` or ``test``).
        options: the :class:`~nemopose.prepare_options.PrepareOptions` of every
            preparation (workers, strict, crop size, mesh sizes, JPEG quality, progress);
            ``crop_size`` ``(H, W)`` is used for every class (default: derived from the
            annotations).
        settings: fields of ``options`` given as keywords (``workers=8, strict=True``).
    Raises:
        PrepareError: a missing folder or list, an unknown class, unreadable CAD models,
            an output folder holding something else, or (strict) any skipped item.
    """
    options = PrepareOptions.of(options, **settings)
    if objects not in OBJECT_MODES:
        raise ValueError(f"objects must be one of {OBJECT_MODES}; got {objects!r}")
    root = Path(root)
    check_source_layout(root, "ObjectNet3D", "--root")
    names = tuple(categories) if categories else OBJECTNET3D_CLASSES
    if len(set(names)) != len(names):
        raise ValueError(f"categories repeat a name: {list(names)}")
    classes_file = root / "Image_sets" / "classes.txt"
    if classes_file.is_file():
        known = set(read_id_list(classes_file))
        unknown = [n for n in names if n not in known]
        if unknown:
            raise PrepareError(
                classes_file, f"does not list the class {unknown[0]!r}{unknown_name_hint(unknown[0], known)}"
            )
    models = {name: load_cad_folder(root / "CAD" / "off" / name) for name in names}
    tasks = []
    for split, list_name in (("train", "train"), ("test", test_list)):
        path = root / "Image_sets" / f"{list_name}.txt"
        if not path.is_file():
            raise PrepareError(path, "image list does not exist")
        seen = set()
        for n, rid in enumerate(read_id_list(path)):
            if rid not in seen:
                seen.add(rid)
                tasks.append(
                    ObjectNetTask(str(root), split, rid, n, tuple((c, len(models[c])) for c in names), objects)
                )
    crop_size = tuple(options.crop_size) if options.crop_size else None
    specs = [
        CategoryPlan(
            name,
            tuple(models[name]),
            ("train", "test"),
            crop_size,
            load_cad_keypoints(root / "CAD" / "mat" / f"{name}.mat", len(models[name])),
        )
        for name in names
    ]
    settings = {"categories": list(names), "objects": objects, "test_list": test_list, **options.manifest_settings()}
    created = {"source": {"dataset": "ObjectNet3D", "root": str(root.resolve())}, "settings": settings}
    return run_preparation(kind="objectnet3d", out=out, categories=specs, tasks=tasks, created=created, options=options)
