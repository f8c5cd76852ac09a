"""Cluttered backgrounds: smooth colour fields, textured regions, random shapes, blur.

Never flat: every background mixes a low-frequency colour field, a few large textured
regions (walls, floors, fabric) and tens of smaller solid or textured shapes, sharp or
out of focus.
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

from .textures import random_color, random_texture, value_noise

__all__ = ["cluttered_background", "random_polygon", "draw_random_shape"]


def _rgb255(color: np.ndarray) -> tuple[int, int, int]:
    return tuple(int(v) for v in np.clip(np.asarray(color) * 255.0 + 0.5, 0, 255))


def random_polygon(
    rng: np.random.Generator, cx: float, cy: float, radius: float, n: int | None = None, jitter: float = 0.4
):
    """A polygon star-shaped about ``(cx, cy)`` (which lies inside it): ``(x, y)`` tuples.

    ``n`` corners at jittered, evenly spread angles (gaps below 180 degrees), radius
    ``radius`` times ``1 +- jitter``.
    """
    n = int(rng.integers(3, 12)) if n is None else n
    angles = (np.arange(n) + rng.uniform(-0.35, 0.35, size=n)) * (2 * np.pi / n) + rng.uniform(0, 2 * np.pi)
    radii = radius * (1.0 + jitter * rng.uniform(-1, 1, size=n))
    return [(float(cx + r * np.cos(a)), float(cy + r * np.sin(a))) for a, r in zip(angles, radii)]


def draw_random_shape(draw: ImageDraw.ImageDraw, rng: np.random.Generator, w: int, h: int, size: float, fill) -> None:
    """Draw one random ellipse, rectangle, polygon or thick line of about ``size`` pixels."""
    cx, cy = rng.uniform(-0.1 * w, 1.1 * w), rng.uniform(-0.1 * h, 1.1 * h)
    kind = rng.random()
    if kind < 0.3:
        rx, ry = size * rng.uniform(0.3, 1.0, size=2)
        draw.ellipse([cx - rx, cy - ry, cx + rx, cy + ry], fill=fill)
    elif kind < 0.55:
        rx, ry = size * rng.uniform(0.2, 1.0, size=2)
        draw.rectangle([cx - rx, cy - ry, cx + rx, cy + ry], fill=fill)
    elif kind < 0.85:
        draw.polygon(random_polygon(rng, cx, cy, size * rng.uniform(0.4, 1.0)), fill=fill)
    else:
        angle = rng.uniform(0, np.pi)
        dx, dy = size * 1.5 * np.cos(angle), size * 1.5 * np.sin(angle)
        draw.line([cx - dx, cy - dy, cx + dx, cy + dy], fill=fill, width=int(max(1, size * rng.uniform(0.03, 0.2))))


def cluttered_background(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A random cluttered background, uint8 ``(h, w, 3)``.

    Half of the backgrounds are drawn at half resolution and upsampled: a cheap defocus,
    so that sharpness alone does not tell the object from its surroundings.
    """
    if rng.random() < 0.5:
        small = _clutter(rng, max(h // 2, 1), max(w // 2, 1))
        return np.asarray(Image.fromarray(small).resize((w, h), Image.Resampling.BILINEAR))
    return _clutter(rng, h, w)


def _clutter(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    # 1. Low-frequency colour field between two random colours, plus per-channel drift.
    c1, c2 = random_color(rng), random_color(rng)
    t = value_noise(rng, max(h // 4, 2), max(w // 4, 2), rng.uniform(2, 6))
    drift = value_noise(rng, max(h // 4, 2), max(w // 4, 2), rng.uniform(2, 5), channels=3) - 0.5
    field = (c1 * (1 - t) + c2 * t + 0.3 * drift).astype(np.float32)
    base = Image.fromarray(np.clip(field * 255 + 0.5, 0, 255).astype(np.uint8)).resize(
        (w, h), Image.Resampling.BILINEAR
    )

    # 2. A few large textured regions (generated at half resolution: cheaper, and the
    # upsampling softens them like out-of-focus surfaces).
    hh, hw = max(h // 2, 1), max(w // 2, 1)
    for _ in range(int(rng.integers(1, 4))):
        tex = Image.fromarray(random_texture(rng, hh, hw, scale=rng.uniform(0.5, 2.0))).resize(
            (w, h), Image.Resampling.BILINEAR
        )
        mask = Image.new("L", (w, h), 0)
        draw = ImageDraw.Draw(mask)
        if rng.random() < 0.5:  # a half-plane-like region (floor, wall)
            pts = random_polygon(rng, rng.uniform(0, w), rng.uniform(0, h), 0.8 * max(w, h), n=5, jitter=0.3)
            draw.polygon(pts, fill=255)
        else:
            for _ in range(int(rng.integers(2, 6))):
                draw_random_shape(draw, rng, w, h, rng.uniform(0.1, 0.4) * max(w, h), 255)
        base.paste(tex, (0, 0), mask)

    # 3. Clutter: many smaller solid shapes and a few textured ones.
    draw = ImageDraw.Draw(base)
    size_scale = 0.5 * (w + h) / 2
    for _ in range(int(rng.integers(15, 45))):
        draw_random_shape(draw, rng, w, h, size_scale * rng.uniform(0.03, 0.3), _rgb255(random_color(rng)))
    for _ in range(int(rng.integers(1, 4))):
        size = size_scale * rng.uniform(0.1, 0.35)
        box = int(2 * size * 1.6) + 2
        tex = Image.fromarray(random_texture(rng, box, box))
        mask = Image.new("L", (box, box), 0)
        mdraw = ImageDraw.Draw(mask)
        mdraw.polygon(random_polygon(rng, box / 2, box / 2, size), fill=255)
        base.paste(tex, (int(rng.uniform(-box / 2, w - box / 2)), int(rng.uniform(-box / 2, h - box / 2))), mask)
    return np.asarray(base)
