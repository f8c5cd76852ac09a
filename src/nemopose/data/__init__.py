"""Data: the prepared-dataset format, its loader, the PASCAL3D+ crop and synthetic data.

Every other part of nemopose reads images and annotations only through
:class:`PreparedDataset` (format: ``docs/data-format.md``).
"""

from .crop import CropResult, CropWindow, apply_crop, crop_mask, crop_object, crop_window, resize_rate
from .dataset import PreparedDataset, collate, project_records
from .format import (
    FORMAT_VERSION,
    MESH_TYPES,
    STANDARD_SPLITS,
    CategoryInfo,
    Keypoint,
    Manifest,
    PreparedFormatError,
    Record,
    azimuth_is_seen,
    read_manifest,
    read_records,
    save_image,
    save_mask,
    split_seen_unseen,
    write_category_meshes,
    write_manifest,
    write_records,
)
from .keypoints import CategoryKeypoints, read_category_keypoints, write_category_keypoints

__all__ = [
    "PreparedDataset",
    "collate",
    "project_records",
    "PreparedFormatError",
    "Record",
    "Keypoint",
    "CategoryKeypoints",
    "read_category_keypoints",
    "write_category_keypoints",
    "CategoryInfo",
    "Manifest",
    "read_manifest",
    "write_manifest",
    "read_records",
    "write_records",
    "write_category_meshes",
    "save_image",
    "save_mask",
    "azimuth_is_seen",
    "split_seen_unseen",
    "FORMAT_VERSION",
    "MESH_TYPES",
    "STANDARD_SPLITS",
    "CropWindow",
    "CropResult",
    "crop_window",
    "crop_object",
    "apply_crop",
    "crop_mask",
    "resize_rate",
]
