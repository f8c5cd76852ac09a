"""Procedural textures for the synthetic benchmark (numpy + Pillow, no files).

2D textures (``random_texture``) fill backgrounds and occluders; the solid 3D texture
(``SolidTexture``) is evaluated at CAD-frame surface points so that the pattern sticks to
the object whatever the viewpoint. Everything is deterministic given the generator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from PIL import Image

__all__ = [
    "random_color",
    "value_noise",
    "random_texture",
    "TEXTURE_KINDS",
    "SolidTexture",
    "sample_solid_texture",
]

TEXTURE_KINDS = ("noise", "stripes", "checker", "dots", "plaid", "gradient", "speckle")


def random_color(rng: np.random.Generator) -> np.ndarray:
    """A random RGB colour in [0, 1] (3,), from a mix of saturated, muted and grey tones."""
    kind = rng.random()
    if kind < 0.2:  # grey
        return np.full(3, rng.uniform(0.05, 0.95))
    hue = rng.random()
    sat = rng.uniform(0.5, 1.0) if kind < 0.6 else rng.uniform(0.1, 0.5)
    val = rng.uniform(0.25, 1.0)
    # HSV -> RGB
    h6 = hue * 6.0
    c = val * sat
    x = c * (1 - abs(h6 % 2 - 1))
    table = [(c, x, 0), (x, c, 0), (0, c, x), (0, x, c), (x, 0, c), (c, 0, x)]
    r, g, b = table[int(h6) % 6]
    return np.array([r, g, b]) + (val - c)


def value_noise(rng: np.random.Generator, h: int, w: int, cells: float, channels: int = 1) -> np.ndarray:
    """Smooth noise in [0, 1], float32 ``(h, w, channels)``: a random grid of about
    ``cells`` cells along the longer side, upsampled bicubically."""
    long_side = max(h, w)
    gh = max(2, int(round(cells * h / long_side)) + 1)
    gw = max(2, int(round(cells * w / long_side)) + 1)
    grid = rng.random((gh, gw, channels)).astype(np.float32)
    out = np.empty((h, w, channels), dtype=np.float32)
    for c in range(channels):
        out[:, :, c] = np.asarray(
            Image.fromarray(np.ascontiguousarray(grid[:, :, c])).resize((w, h), Image.Resampling.BICUBIC)
        )
    return np.clip(out, 0.0, 1.0)


def _coords(h: int, w: int, angle: float):
    """Rotated pixel coordinates (u, v), float32 (h, w) each."""
    c, s = np.float32(np.cos(angle)), np.float32(np.sin(angle))
    x = np.arange(w, dtype=np.float32)[None, :]
    y = np.arange(h, dtype=np.float32)[:, None]
    return x * c + y * s, y * c - x * s


def random_texture(rng: np.random.Generator, h: int, w: int, kind: str | None = None, scale: float = 1.0) -> np.ndarray:
    """A random texture, uint8 ``(h, w, 3)``.

    Args:
        kind: one of ``TEXTURE_KINDS`` (random if None).
        scale: multiplies the pattern's period (1 = periods of roughly 4-40 px).
    """
    if kind is None:
        kind = TEXTURE_KINDS[rng.integers(len(TEXTURE_KINDS))]
    c1, c2 = random_color(rng), random_color(rng)
    if kind == "noise":
        t = value_noise(rng, h, w, rng.uniform(4, 40) / scale)
        fine = value_noise(rng, h, w, rng.uniform(40, 120) / scale)
        t = 0.7 * t + 0.3 * fine
    elif kind == "stripes":
        u, _ = _coords(h, w, rng.uniform(0, np.pi))
        period = rng.uniform(4, 40) * scale
        t = 0.5 + 0.5 * np.sin(2 * np.pi * u / period)
        if rng.random() < 0.5:
            t = (t > 0.5).astype(np.float32)
        t = t[..., None]
    elif kind == "checker":
        u, v = _coords(h, w, rng.uniform(0, np.pi))
        size = rng.uniform(6, 40) * scale
        t = ((np.floor(u / size) + np.floor(v / size)) % 2)[..., None]
    elif kind == "dots":
        u, v = _coords(h, w, rng.uniform(0, np.pi))
        period = rng.uniform(8, 40) * scale
        du = (u % period) - period / 2
        dv = (v % period) - period / 2
        t = ((du**2 + dv**2) < (rng.uniform(0.15, 0.45) * period) ** 2).astype(np.float32)[..., None]
    elif kind == "plaid":
        u, v = _coords(h, w, rng.uniform(0, np.pi))
        p1, p2 = rng.uniform(6, 40, size=2) * scale
        t = (0.5 + 0.25 * np.sin(2 * np.pi * u / p1) + 0.25 * np.sin(2 * np.pi * v / p2))[..., None]
    elif kind == "gradient":
        u, _ = _coords(h, w, rng.uniform(0, 2 * np.pi))
        span = max(float(u.max() - u.min()), 1.0)
        t = ((u - u.min()) / span)[..., None]
    elif kind == "speckle":
        t = (rng.random((h, w, 1)) < rng.uniform(0.05, 0.4)).astype(np.float32)
        t = 0.5 * t + 0.5 * value_noise(rng, h, w, rng.uniform(3, 15))
    else:
        raise ValueError(f"unknown texture kind {kind!r}; expected one of {TEXTURE_KINDS}")
    # Map t in [0, 1] through a 256-entry colour ramp (much faster than mixing floats).
    index = np.clip(np.asarray(t[..., 0], dtype=np.float32) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    ramp = np.linspace(0.0, 1.0, 256)[:, None]
    lut = np.clip((c1[None, :] * (1 - ramp) + c2[None, :] * ramp) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return lut[index]


@dataclass(frozen=True)
class SolidTexture:
    """A 3D texture on CAD-frame points: the base colour modulated by a sum of waves.

    ``colour(p) = base * (1 + amplitude * sum_k w_k sin(p . freq_k + phase_k))``, optionally
    mixed with a second colour by a thresholded wave (stripes, e.g. a painted band).

    Attributes:
        freqs: (K, 3) wave vectors (radians per CAD unit); phases, weights: (K,).
        amplitude: strength of the modulation.
        stripe_color: (3,) second colour or None; stripe_freq: (3,); stripe_width in [0, 1].
    """

    freqs: np.ndarray
    phases: np.ndarray
    weights: np.ndarray
    amplitude: float
    stripe_color: np.ndarray | None = None
    stripe_freq: np.ndarray | None = None
    stripe_width: float = 0.0

    def apply(self, base: np.ndarray, points_obj: np.ndarray) -> np.ndarray:
        """Colours (N, 3) in [0, 1] for base colours (N, 3) at CAD points (N, 3)."""
        freqs = self.freqs.T.astype(points_obj.dtype)
        waves = np.sin(points_obj @ freqs + self.phases.astype(points_obj.dtype)) @ self.weights.astype(
            points_obj.dtype
        )
        out = base * (1.0 + np.asarray(self.amplitude, dtype=points_obj.dtype) * waves[:, None])
        if self.stripe_color is not None:
            s = np.sin(points_obj @ self.stripe_freq.astype(points_obj.dtype)) > np.cos(np.pi * self.stripe_width)
            band = self.stripe_color.astype(out.dtype)[None, :] * (
                1.0 + 0.5 * np.asarray(self.amplitude, dtype=out.dtype) * waves[:, None]
            )
            out = np.where(s[:, None], band, out)
        return np.clip(out, 0.0, 1.0)


def sample_solid_texture(rng: np.random.Generator) -> SolidTexture:
    """A random solid texture: smooth ("paint"), grainy ("wood"/"fabric") or banded."""
    style = rng.random()
    k = 4
    directions = rng.normal(size=(k, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    if style < 0.4:  # smooth paint: low frequencies, weak
        mags = rng.uniform(2.0, 8.0, size=k)
        amplitude = rng.uniform(0.03, 0.12)
    elif style < 0.8:  # grain: one dominant high frequency plus low ones
        mags = np.concatenate([[rng.uniform(40.0, 120.0)], rng.uniform(3.0, 15.0, size=k - 1)])
        amplitude = rng.uniform(0.08, 0.25)
    else:  # mottled
        mags = rng.uniform(10.0, 40.0, size=k)
        amplitude = rng.uniform(0.1, 0.3)
    weights = rng.uniform(0.5, 1.0, size=k)
    weights /= weights.sum()
    stripe_color = stripe_freq = None
    stripe_width = 0.0
    if rng.random() < 0.2:
        stripe_color = random_color(rng)
        d = rng.normal(size=3)
        stripe_freq = d / np.linalg.norm(d) * rng.uniform(8.0, 30.0)
        stripe_width = rng.uniform(0.1, 0.35)
    return SolidTexture(
        freqs=directions * mags[:, None],
        phases=rng.uniform(0, 2 * np.pi, size=k),
        weights=weights,
        amplitude=float(amplitude),
        stripe_color=stripe_color,
        stripe_freq=stripe_freq,
        stripe_width=float(stripe_width),
    )
