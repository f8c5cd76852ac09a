"""OccludedPASCAL3D+-style occlusion: textured occluders pasted over the object.

For level ``k`` the occluders cover a fraction of the object's visible area (its mask in
the unoccluded image) inside ``OCCLUSION_BANDS[k]`` (20-40 / 40-60 / 60-80 %), measured
from the masks. Each occluder is star-shaped about its centre, so the covered fraction
grows monotonically with its scale and a bisection on the scale hits any target. Further
occluders away from the object then cover part of the background (best effort towards
``BACKGROUND_BANDS[k]``, as in the FGLk_BGLk folders), never moving the object ratio out
of its band.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from PIL import Image, ImageDraw

from ..format import OCCLUSION_BANDS
from .background import random_polygon
from .textures import random_texture, value_noise

__all__ = [
    "OCCLUSION_BANDS",
    "BACKGROUND_BANDS",
    "OcclusionResult",
    "ShapeOccluder",
    "CutoutOccluder",
    "occlusion_ratio",
    "occlude",
]

#: Background fraction covered, per level (OccludedPASCAL3D+ BGL1..3).
BACKGROUND_BANDS = {0: (0.0, 0.0), 1: (0.0, 0.2), 2: (0.2, 0.4), 3: (0.4, 0.6)}


#: ``(rng, h, w) -> uint8 (h, w, 3)``: what fills a polygon or ellipse occluder.
Fill = Callable[[np.random.Generator, int, int], np.ndarray]


class OcclusionError(RuntimeError):
    """No occluder arrangement within the level's band was found (object too small?)."""


def occlusion_ratio(occluder_mask: np.ndarray, object_mask: np.ndarray) -> float:
    """Fraction of ``object_mask`` pixels covered by ``occluder_mask`` (0 if the object is empty)."""
    area = int(object_mask.sum())
    if area == 0:
        return 0.0
    return float(np.logical_and(occluder_mask, object_mask).sum()) / area


class ShapeOccluder:
    """A textured polygon or ellipse of unit radius, drawn at ``scale`` pixels radius.

    Star-shaped about its centre: ``mask(s1)`` is inside ``mask(s2)`` when ``s1 < s2``.
    """

    def __init__(self, rng: np.random.Generator, fill: Fill | None = None):
        self.fill = fill  # a photo crop (.photos); None: a procedural texture
        self.kind = "ellipse" if rng.random() < 0.3 else "polygon"
        self.angle = rng.uniform(0, np.pi)
        self.aspect = float(np.exp(rng.uniform(np.log(0.35), 0.0)))  # minor / major axis
        if self.kind == "polygon":
            pts = np.array(random_polygon(rng, 0.0, 0.0, 1.0, n=int(rng.integers(4, 14)), jitter=0.35))
        else:
            t = np.linspace(0, 2 * np.pi, 48, endpoint=False)
            pts = np.stack([np.cos(t), np.sin(t)], axis=1)
        pts[:, 1] *= self.aspect
        c, s = np.cos(self.angle), np.sin(self.angle)
        self.unit = pts @ np.array([[c, s], [-s, c]])  # (n, 2) rotated outline
        self.texture_seed = int(rng.integers(2**31))

    def max_scale(self, limit: float) -> float:
        """Largest scale worth trying (any, up to ``limit``: drawn polygons stay sharp)."""
        return limit

    def mask(self, scale: float, centre, size) -> np.ndarray:
        H, W = size
        img = Image.new("1", (W, H), 0)
        pts = self.unit * scale + np.asarray(centre)[None, :]
        ImageDraw.Draw(img).polygon([tuple(p) for p in pts], fill=1)
        return np.asarray(img)

    def paint(self, image: np.ndarray, scale: float, centre, mask: np.ndarray) -> None:
        """Paint the texture into ``image`` (uint8 (H, W, 3), in place) where ``mask``."""
        rng = np.random.default_rng(self.texture_seed)
        ys, xs = np.nonzero(mask)
        if ys.size == 0:
            return
        y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
        if self.fill is not None:
            tex = self.fill(rng, y1 - y0, x1 - x0).astype(np.float32)
        else:
            tex = random_texture(rng, y1 - y0, x1 - x0, scale=float(rng.uniform(0.5, 2.0))).astype(np.float32)
        # A soft shading gradient so the occluder does not look perfectly flat.
        shade = 0.75 + 0.5 * value_noise(rng, y1 - y0, x1 - x0, rng.uniform(1.5, 3.0))
        tex = np.clip(tex * shade, 0, 255).astype(np.uint8)
        sub = mask[y0:y1, x0:x1]
        image[y0:y1, x0:x1][sub] = tex[sub]


class CutoutOccluder:
    """An object-like cut-out (RGBA, e.g. a rendered object of another category), resized
    to ``scale`` pixels half-diagonal about its alpha centroid."""

    def __init__(self, rgba: np.ndarray):
        rgba = np.asarray(rgba)
        if rgba.ndim != 3 or rgba.shape[2] != 4 or not rgba[..., 3].any():
            raise ValueError(f"expected a non-empty RGBA cut-out (h, w, 4); got {rgba.shape}")
        ys, xs = np.nonzero(rgba[..., 3] >= 128)
        self.rgba = Image.fromarray(np.ascontiguousarray(rgba[ys.min() : ys.max() + 1, xs.min() : xs.max() + 1]))
        self.half_diag = 0.5 * float(np.hypot(*self.rgba.size))

    def max_scale(self, limit: float) -> float:
        """At most twice the native size: more would look blocky."""
        return min(limit, 2.0 * self.half_diag)

    def _placed(self, scale: float, centre, size):
        H, W = size
        f = max(scale / self.half_diag, 1e-3)
        w, h = max(1, int(round(self.rgba.width * f))), max(1, int(round(self.rgba.height * f)))
        patch = self.rgba.resize((w, h), Image.Resampling.BILINEAR)
        x0, y0 = int(round(centre[0] - w / 2)), int(round(centre[1] - h / 2))
        canvas = Image.new("RGBA", (W, H), (0, 0, 0, 0))
        canvas.paste(patch, (x0, y0))
        return np.asarray(canvas)

    def mask(self, scale: float, centre, size) -> np.ndarray:
        return self._placed(scale, centre, size)[..., 3] >= 128

    def paint(self, image: np.ndarray, scale: float, centre, mask: np.ndarray) -> None:
        placed = self._placed(scale, centre, image.shape[:2])
        image[mask] = placed[..., :3][mask]


@dataclass(frozen=True)
class OcclusionResult:
    """An occluded image and its measurements.

    Attributes:
        image: uint8 (H, W, 3).
        occluder_mask: bool (H, W), union of the occluders.
        occlusion: fraction of the object mask covered.
        background_occlusion: fraction of the non-object pixels covered.
        num_occluders: how many occluders were pasted.
    """

    image: np.ndarray
    occluder_mask: np.ndarray
    occlusion: float
    background_occlusion: float
    num_occluders: int


def _bisect_scale(
    occluder, centre, size, base: np.ndarray, region: np.ndarray, goal: float, area: int, s_max: float, steps: int = 22
):
    """Scale whose mask, united with ``base``, covers about ``goal`` of ``region``.

    Returns ``(scale, mask)`` of the closest value found.
    """
    lo, hi = 0.0, s_max
    best = None
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        m = occluder.mask(mid, centre, size)
        covered = float(np.logical_and(np.logical_or(base, m), region).sum()) / area
        if best is None or abs(covered - goal) < abs(best[2] - goal):
            best = (mid, m, covered)
        if abs(covered - goal) < 0.01:
            break
        if covered < goal:
            lo = mid
        else:
            hi = mid
    return best


def occlude(
    image: np.ndarray,
    object_mask: np.ndarray,
    level: int,
    rng: np.random.Generator,
    cutout_source: Callable[[np.random.Generator], np.ndarray] | None = None,
    cutout_probability: float = 0.4,
    max_attempts: int = 8,
    fill_source: Fill | None = None,
) -> OcclusionResult:
    """Paste textured occluders over ``image`` until the object ratio is in the level's band.

    Args:
        image: uint8 (H, W, 3) unoccluded image (not modified).
        object_mask: bool (H, W) the object's visible pixels in ``image``.
        level: 1, 2 or 3.
        cutout_source: optional ``rng -> RGBA (h, w, 4)`` producing object-like cut-outs,
            used for a share ``cutout_probability`` of the occluders.
        fill_source: optional ``(rng, h, w) -> uint8 (h, w, 3)`` filling the polygon and
            ellipse occluders (photo crops, :mod:`.photos`) instead of procedural textures.
    Raises:
        OcclusionError: when the object mask is empty or no arrangement hit the band.
    """
    if level not in (1, 2, 3):
        raise ValueError(f"occlusion level must be 1, 2 or 3; got {level}")
    object_mask = np.asarray(object_mask, dtype=bool)
    if int(object_mask.sum()) == 0:
        raise OcclusionError("the object mask is empty")

    def new_occluder():
        if cutout_source is not None and rng.random() < cutout_probability:
            return CutoutOccluder(cutout_source(rng))
        return ShapeOccluder(rng, fill_source)

    union, placed = _cover_object(object_mask, level, rng, new_occluder, max_attempts)
    union = _cover_background(object_mask, level, rng, new_occluder, max_attempts, union, placed)

    out = np.array(image, dtype=np.uint8, copy=True)
    for occ, scale, centre, m in placed:
        occ.paint(out, scale, centre, m)
    background = ~object_mask
    bg_area = int(background.sum())
    return OcclusionResult(
        image=out,
        occluder_mask=union,
        occlusion=occlusion_ratio(union, object_mask),
        background_occlusion=float(np.logical_and(union, background).sum()) / bg_area if bg_area else 0.0,
        num_occluders=len(placed),
    )


def _cover_object(object_mask: np.ndarray, level: int, rng: np.random.Generator, new_occluder, max_attempts: int):
    """Occluders centred on the object until their union covers a share of it inside the
    level's band: ``(union, placed)``, union bool (H, W) and placed a list of
    ``(occluder, scale, centre, mask)``.

    Each attempt draws a target share in the band and k = 1-3 occluders that share it;
    an attempt that misses the band is dropped whole. Raises OcclusionError when all
    ``max_attempts`` miss.
    """
    H, W = object_mask.shape
    area = int(object_mask.sum())
    lo, hi = OCCLUSION_BANDS[level]
    s_max = float(np.hypot(H, W))
    ys, xs = np.nonzero(object_mask)
    box_size = float(max(ys.max() - ys.min(), xs.max() - xs.min(), 1))
    for _ in range(max_attempts):
        target = rng.uniform(lo + 0.03, hi - 0.03)
        k = int(rng.integers(1, 4))
        union = np.zeros((H, W), dtype=bool)
        placed = []
        ratio = 0.0
        # k occluders share the target; a few spares make up for cut-outs that cannot
        # grow enough (they are not enlarged beyond twice their native size).
        for j in range(k + 3):
            free = object_mask & ~union
            fy, fx = np.nonzero(free)
            if fy.size == 0:
                break
            pick = rng.integers(fy.size)
            centre = np.array([fx[pick], fy[pick]], dtype=np.float64) + rng.normal(0, 0.15 * box_size, size=2)
            occ = new_occluder()
            goal = target * min(j + 1, k) / k
            scale, m, covered = _bisect_scale(occ, centre, (H, W), union, object_mask, goal, area, occ.max_scale(s_max))
            if covered > hi:
                continue
            union |= m
            placed.append((occ, scale, centre, m))
            ratio = occlusion_ratio(union, object_mask)
            if j + 1 >= k and ratio >= lo:
                break
        if lo <= ratio <= hi:
            return union, placed
    raise OcclusionError(f"no occluders covering {lo:.0%}-{hi:.0%} of the object found in {max_attempts} attempts")


def _cover_background(
    object_mask: np.ndarray, level: int, rng: np.random.Generator, new_occluder, max_attempts: int, union, placed: list
) -> np.ndarray:
    """Best effort towards the level's background share: occluders centred on background
    pixels, each kept only when the object's share stays in its band. Appends them to
    ``placed``; returns the new union."""
    lo, hi = OCCLUSION_BANDS[level]
    bg_lo, bg_hi = BACKGROUND_BANDS[level]
    background = ~object_mask
    bg_area = int(background.sum())
    if bg_area == 0 or bg_hi <= 0:
        return union
    H, W = object_mask.shape
    s_max = float(np.hypot(H, W))
    bg_target = rng.uniform(bg_lo + 0.02, bg_hi - 0.02)
    for _ in range(2 * max_attempts):
        bg_ratio = float(np.logical_and(union, background).sum()) / bg_area
        if bg_ratio >= bg_target:
            break
        by, bx = np.nonzero(background & ~union)
        if by.size == 0:
            break
        pick = rng.integers(by.size)
        centre = np.array([bx[pick], by[pick]], dtype=np.float64)
        occ = new_occluder()
        goal = min(bg_target, bg_ratio + rng.uniform(0.05, 0.25))
        scale, m, covered = _bisect_scale(occ, centre, (H, W), union, background, goal, bg_area, occ.max_scale(s_max))
        trial = union | m
        if lo <= occlusion_ratio(trial, object_mask) <= hi:
            union = trial
            placed.append((occ, scale, centre, m))
    return union
