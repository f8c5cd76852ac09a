"""The PASCAL3D+ crop rule, shared by the synthetic benchmark and real-data preparation.

The published NeMo numbers use this preparation (the paper's release):

1. resize the whole image by ``rate = distance / 5`` so that every object appears as it
   would at distance 5 (fallback when ``distance <= 0``: ``rate = 224 / min(box side)``);
2. cut a fixed ``H x W`` box centred on the principal point ``(px, py) * rate``,
   zero-padded where it leaves the image.

Here the resize and the cut happen in one Pillow ``resize(..., box=...)`` call, so the
scale is exactly ``rate`` (no rounding of the resized image size) and the principal point
lands exactly at ``(W / 2, H / 2)`` in the crop. Pixel frames follow
``docs/conventions.md``: column ``j`` covers ``[j, j + 1)``.

A point ``(x, y)`` of the original image goes to ``(x * rate - x0, y * rate - y0)`` in the
crop, with ``(x0, y0) = (px * rate - W / 2, py * rate - H / 2)`` the crop's top-left corner
in resized-image pixels (:meth:`CropWindow.to_crop`). The camera of the crop is the
original camera with the principal point moved there and the focal multiplied by ``rate``
(the viewport stays), see :meth:`CropWindow.crop_focal`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from PIL import Image

__all__ = [
    "REFERENCE_DISTANCE",
    "FALLBACK_BOX_SIDE",
    "CropWindow",
    "resize_rate",
    "crop_window",
    "apply_crop",
    "crop_mask",
    "CropResult",
    "crop_object",
]

#: Objects are rescaled to look as they would at this distance.
REFERENCE_DISTANCE = 5.0
#: Without a distance (``<= 0``) the shorter box side is scaled to this many pixels.
FALLBACK_BOX_SIDE = 224.0


def resize_rate(distance: float, box=None) -> float:
    """The PASCAL3D+ resize rate ``distance / 5``; ``224 / min(box side)`` if ``distance <= 0``.

    Args:
        distance: annotated camera distance (CAD units); ``<= 0`` means unknown.
        box: ``[x1, y1, x2, y2]`` object box in original-image pixels (only needed for the
            fallback).
    Returns:
        the positive scale factor applied to the whole image.
    Raises:
        ValueError: if the fallback is needed and the box is missing or degenerate.
    """
    distance = float(distance)
    if math.isfinite(distance) and distance > 0:
        return distance / REFERENCE_DISTANCE
    if box is None:
        raise ValueError(f"distance is {distance} and no object box was given for the fallback rate")
    x1, y1, x2, y2 = (float(v) for v in box)
    side = min(x2 - x1, y2 - y1)
    if not (math.isfinite(side) and side > 0):
        raise ValueError(f"distance is {distance} and the object box {list(box)} has no positive side")
    return FALLBACK_BOX_SIDE / side


@dataclass(frozen=True)
class CropWindow:
    """Where a crop lies in an original image.

    Attributes:
        rate: scale from original-image pixels to crop pixels.
        origin: ``(x0, y0)`` top-left corner of the crop in resized-image pixels (floats).
        crop_size: ``(H, W)`` of the crop.
        image_size: ``(H, W)`` of the original image.
    """

    rate: float
    origin: tuple[float, float]
    crop_size: tuple[int, int]
    image_size: tuple[int, int]

    @property
    def principal_crop(self) -> tuple[float, float]:
        """``(px, py)`` in crop pixels: always ``(W / 2, H / 2)``."""
        return (self.crop_size[1] / 2.0, self.crop_size[0] / 2.0)

    def to_crop(self, points_orig) -> np.ndarray:
        """Original-image pixels ``(..., 2)`` of ``(x, y)`` -> crop pixels ``(..., 2)``."""
        points = np.asarray(points_orig, dtype=np.float64)
        return points * self.rate - np.asarray(self.origin)

    def box_to_crop(self, box_orig) -> np.ndarray:
        """``[x1, y1, x2, y2]`` in original pixels -> the same box in crop pixels (4,)."""
        box = np.asarray(box_orig, dtype=np.float64).reshape(2, 2)
        return self.to_crop(box).reshape(4)

    def crop_focal(self, focal: float) -> float:
        """The focal of the crop's camera (the viewport is unchanged)."""
        return float(focal) * self.rate

    def valid_region(self) -> tuple[int, int, int, int]:
        """``(cx0, cy0, cx1, cy1)``: crop pixels ``[cx0, cx1) x [cy0, cy1)`` that lie fully
        inside the original image; the rest of the crop is zero padding."""
        H, W = self.crop_size
        h, w = self.image_size
        x0, y0 = self.origin
        # Small tolerance so that an image edge that falls on a crop pixel edge (up to
        # rounding) still counts as inside.
        eps = 1e-6
        cx0 = min(max(math.ceil(-x0 - eps), 0), W)
        cy0 = min(max(math.ceil(-y0 - eps), 0), H)
        cx1 = max(min(math.floor(w * self.rate - x0 + eps), W), cx0)
        cy1 = max(min(math.floor(h * self.rate - y0 + eps), H), cy0)
        return cx0, cy0, cx1, cy1


def crop_window(image_size, principal, rate: float, crop_size) -> CropWindow:
    """The crop of size ``crop_size`` centred on ``principal * rate``.

    Args:
        image_size: ``(H, W)`` of the original image.
        principal: ``(px, py)`` principal point in original-image pixels.
        rate: the resize rate (see :func:`resize_rate`).
        crop_size: ``(H, W)`` of the crop.
    """
    rate = float(rate)
    if not (math.isfinite(rate) and rate > 0):
        raise ValueError(f"resize rate must be positive and finite; got {rate}")
    H, W = (int(v) for v in crop_size)
    h, w = (int(v) for v in image_size)
    if H <= 0 or W <= 0 or h <= 0 or w <= 0:
        raise ValueError(f"sizes must be positive; got crop {crop_size}, image {image_size}")
    px, py = (float(v) for v in principal)
    if not (math.isfinite(px) and math.isfinite(py)):
        raise ValueError(f"principal point must be finite; got {principal}")
    return CropWindow(rate=rate, origin=(px * rate - W / 2.0, py * rate - H / 2.0), crop_size=(H, W), image_size=(h, w))


def _to_pil(image) -> Image.Image:
    if isinstance(image, Image.Image):
        return image
    array = np.asarray(image)
    if array.dtype == bool:
        array = array.astype(np.uint8) * 255
    if array.dtype != np.uint8:
        raise ValueError(f"expected a uint8 or bool image array; got dtype {array.dtype}")
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[:, :, 0]
    if array.ndim not in (2, 3) or (array.ndim == 3 and array.shape[2] not in (3, 4)):
        raise ValueError(f"expected an image of shape (H, W), (H, W, 3) or (H, W, 4); got {array.shape}")
    return Image.fromarray(array)


def apply_crop(image, window: CropWindow, resample: int = Image.Resampling.BILINEAR) -> np.ndarray:
    """Resize ``image`` by ``window.rate`` and cut the window out, zero-padded.

    Args:
        image: the original image, a PIL image or a uint8/bool array ``(h, w)`` or
            ``(h, w, C)`` with ``(h, w) == window.image_size``.
        window: from :func:`crop_window`.
        resample: a Pillow resampling filter (bilinear by default; Pillow's resize
            filters antialias when shrinking).
    Returns:
        uint8 array ``(H, W)`` or ``(H, W, C)`` (bool input gives a uint8 0/255 array).
    """
    pil = _to_pil(image)
    h, w = window.image_size
    if (pil.height, pil.width) != (h, w):
        raise ValueError(f"image is {pil.height}x{pil.width} but the crop window was made for {h}x{w}")
    H, W = window.crop_size
    channels = len(pil.getbands())
    out = np.zeros((H, W) if channels == 1 else (H, W, channels), dtype=np.uint8)
    cx0, cy0, cx1, cy1 = window.valid_region()
    if cx1 <= cx0 or cy1 <= cy0:
        return out
    x0, y0 = window.origin
    r = window.rate
    # Source region of the valid crop pixels; clamp rounding noise into the image.
    box = (
        min(max((cx0 + x0) / r, 0.0), w),
        min(max((cy0 + y0) / r, 0.0), h),
        min(max((cx1 + x0) / r, 0.0), w),
        min(max((cy1 + y0) / r, 0.0), h),
    )
    part = pil.resize((cx1 - cx0, cy1 - cy0), resample=resample, box=box)
    out[cy0:cy1, cx0:cx1] = np.asarray(part)
    return out


def crop_mask(mask, window: CropWindow) -> np.ndarray:
    """Crop a boolean mask ``(h, w)`` like the image (bilinear, then ``>= 0.5``) -> bool ``(H, W)``."""
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"expected a mask of shape (H, W); got {mask.shape}")
    cropped = apply_crop(mask.astype(bool), window, resample=Image.Resampling.BILINEAR)
    return cropped >= 128


@dataclass(frozen=True)
class CropResult:
    """A prepared crop and its annotation in crop pixels.

    Attributes:
        image: uint8 ``(H, W, C)`` (or ``(H, W)``) crop.
        window: where the crop lies in the original image.
        principal: ``(px, py)`` in crop pixels (``(W / 2, H / 2)``).
        focal: the focal of the crop's camera (original focal times ``rate``).
        box: ``[x1, y1, x2, y2]`` object box in crop pixels (may leave the crop), or None.
    """

    image: np.ndarray
    window: CropWindow
    principal: tuple[float, float]
    focal: float
    box: tuple[float, float, float, float] | None


def crop_object(image, principal, distance: float, crop_size, focal: float = 1.0, box=None) -> CropResult:
    """The whole PASCAL3D+ preparation of one object: rate, resize, centred crop.

    Args:
        image: original image, PIL or uint8 array ``(h, w[, C])``.
        principal: ``(px, py)`` in original-image pixels.
        distance: annotated distance (``<= 0``: use the box fallback).
        crop_size: ``(H, W)``.
        focal: annotated focal (1 in PASCAL3D+).
        box: ``[x1, y1, x2, y2]`` object box in original pixels (needed for the fallback).
    """
    pil = _to_pil(image)
    rate = resize_rate(distance, box)
    window = crop_window((pil.height, pil.width), principal, rate, crop_size)
    box_crop = None if box is None else tuple(float(v) for v in window.box_to_crop(box))
    return CropResult(
        image=apply_crop(pil, window),
        window=window,
        principal=window.principal_crop,
        focal=window.crop_focal(focal),
        box=box_crop,
    )
