"""Training augmentation that keeps the annotations valid: photometric changes only.

NeMo's targets are the projected mesh vertices at the annotated pose. Any geometric
change of the image (crop, scale, rotation, flip) would have to move those targets, and
a horizontal flip is not even a pose of the same object unless the mesh is mirror
symmetric and its vertex correspondence is mirrored as well; a plain flip would teach
wrong vertex features. So only the pixel values change here: every annotation
(``vertices_2d``, ``visible``, pose, boxes, masks) stays exactly as it was.

:func:`photometric_jitter`, each part drawn independently from the given generator:

* brightness: multiply by ``U(1 - b, 1 + b)``;
* contrast: blend with the image's mean grey level by ``U(1 - c, 1 + c)``;
* saturation: blend with the per-pixel grey by ``U(1 - s, 1 + s)``;
* blur: with probability ``p_blur``, a separable Gaussian of sd ``U(0.1, max_sigma)`` pixels;
* noise: Gaussian noise of sd ``U(0, max_noise)``;

then clip to ``[0, 1]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

__all__ = ["PhotometricJitter", "photometric_jitter"]


@dataclass(frozen=True)
class PhotometricJitter:
    """Strengths of :func:`photometric_jitter` (defaults: mild, camera-like)."""

    brightness: float = 0.25
    contrast: float = 0.25
    saturation: float = 0.3
    p_blur: float = 0.3
    max_sigma: float = 1.5
    max_noise: float = 0.03


def _uniform(generator: torch.Generator, lo: float, hi: float) -> float:
    return lo + (hi - lo) * float(torch.rand((), generator=generator))


def _gaussian_blur(image: torch.Tensor, sigma: float) -> torch.Tensor:
    radius = max(1, int(round(3.0 * sigma)))
    x = torch.arange(-radius, radius + 1, dtype=image.dtype)
    kernel = torch.exp(-0.5 * (x / sigma) ** 2)
    kernel = kernel / kernel.sum()
    c = image.shape[0]
    img = image[None]  # (1, 3, H, W)
    # Reflect padding keeps the borders' brightness (zero padding would darken them).
    img = F.pad(img, (radius, radius, 0, 0), mode="reflect" if image.shape[2] > radius else "replicate")
    img = F.conv2d(img, kernel.view(1, 1, 1, -1).expand(c, 1, 1, -1), groups=c)
    img = F.pad(img, (0, 0, radius, radius), mode="reflect" if image.shape[1] > radius else "replicate")
    img = F.conv2d(img, kernel.view(1, 1, -1, 1).expand(c, 1, -1, 1), groups=c)
    return img[0]


def photometric_jitter(image: torch.Tensor, generator: torch.Generator, params: PhotometricJitter = PhotometricJitter()) -> torch.Tensor:
    """A photometrically changed copy of ``image`` (3, H, W) RGB in [0, 1].

    Deterministic for a given generator state; the shape, dtype and value range stay,
    and nothing geometric changes (see the module docstring).
    """
    if image.dim() != 3 or image.shape[0] != 3:
        raise ValueError(f"expected an image of shape (3, H, W); got {tuple(image.shape)}")
    img = image.to(torch.float32)
    img = img * _uniform(generator, 1 - params.brightness, 1 + params.brightness)
    c = _uniform(generator, 1 - params.contrast, 1 + params.contrast)
    grey = (0.299 * img[0] + 0.587 * img[1] + 0.114 * img[2])[None]
    img = (img - grey.mean()) * c + grey.mean()
    s = _uniform(generator, 1 - params.saturation, 1 + params.saturation)
    grey = (0.299 * img[0] + 0.587 * img[1] + 0.114 * img[2])[None]
    img = (img - grey) * s + grey
    if float(torch.rand((), generator=generator)) < params.p_blur:
        img = _gaussian_blur(img, _uniform(generator, 0.1, params.max_sigma))
    sd = _uniform(generator, 0.0, params.max_noise)
    if sd > 0:
        img = img + sd * torch.randn(img.shape, generator=generator)
    return img.clamp_(0.0, 1.0).to(image.dtype)
