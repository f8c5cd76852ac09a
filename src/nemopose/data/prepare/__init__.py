"""Real datasets -> the prepared format (``nemopose prepare ...``).

* :func:`prepare_pascal3d`: PASCAL3D+ release 1.1, ImageNet subset, with
  OccludedPASCAL3D+ (``test_L1..test_L3``) when its folder is given;
* :func:`prepare_objectnet3d`: ObjectNet3D (the 18 NeMo classes by default);
* :class:`PrepareOptions`: the settings both take (workers, strict, crop size, mesh
  sizes, JPEG quality, progress), also as keywords.

The output is the format of :mod:`nemopose.data.format`, so training, inference and
evaluation need no dataset-specific code. Skipped items are counted by reason
(:data:`REASONS`) in the manifest's ``created.summary`` and listed one per line in
``prepare_problems.jsonl``.
"""

from ...prepare_options import PrepareOptions
from .annotation import VIEWPOINT_FIELDS, AnnotationError, ImageAnnotation, ObjectAnnotation, read_annotation
from .common import (
    REASONS,
    CropPlan,
    PrepareError,
    PrepareResult,
    Problem,
    auto_crop_size,
    format_summary,
    parse_crop_size,
)
from .objectnet3d import OBJECTNET3D_CLASSES, prepare_objectnet3d
from .occluded import OCCLUSION_LEVELS, OcclusionAnnotation, OcclusionFileError, read_occlusion_file
from .pascal3d import PASCAL3D_CLASSES, PASCAL3D_CROP_SIZES, PASCAL3D_SUBTYPES, prepare_pascal3d

__all__ = [
    "prepare_pascal3d",
    "prepare_objectnet3d",
    "PrepareOptions",
    "PrepareError",
    "PrepareResult",
    "Problem",
    "REASONS",
    "CropPlan",
    "format_summary",
    "parse_crop_size",
    "auto_crop_size",
    "read_annotation",
    "AnnotationError",
    "ImageAnnotation",
    "ObjectAnnotation",
    "VIEWPOINT_FIELDS",
    "read_occlusion_file",
    "OcclusionAnnotation",
    "OcclusionFileError",
    "OCCLUSION_LEVELS",
    "PASCAL3D_CLASSES",
    "PASCAL3D_CROP_SIZES",
    "PASCAL3D_SUBTYPES",
    "OBJECTNET3D_CLASSES",
]
