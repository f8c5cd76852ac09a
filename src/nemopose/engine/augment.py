"""Training augmentation that keeps the annotations valid.

NeMo's targets are the projected mesh vertices at the annotated pose. Any geometric
change of the image (crop, scale, rotation, flip) would have to move those targets, and
a horizontal flip is not even a pose of the same object unless the mesh is mirror
symmetric and its vertex correspondence is mirrored as well; a plain flip would teach
wrong vertex features. So the pose, ``vertices_2d`` and boxes never change here.

:func:`photometric_jitter` changes pixel values only, each part drawn independently
from the given generator:

* brightness: multiply by ``U(1 - b, 1 + b)``;
* contrast: blend with the image's mean grey level by ``U(1 - c, 1 + c)``;
* saturation: blend with the per-pixel grey by ``U(1 - s, 1 + s)``;
* blur: with probability ``p_blur``, a separable Gaussian of sd ``U(0.1, max_sigma)`` pixels;
* noise: Gaussian noise of sd ``U(0, max_noise)``;

then clip to ``[0, 1]``.

:func:`paste_patches` is occlusion augmentation in the manner of CutMix: rectangles and
ellipses cut from another training image are pasted over the object box, and it returns
the covered pixels, so that the caller marks the vertices under a patch as not visible
(NeMo then does not train their features there, and their cells may be drawn as
background samples). It uses nothing of the synthetic benchmark's occluders: the
patches are plain shapes filled with training images.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

__all__ = ["PhotometricJitter", "photometric_jitter", "OccluderPatches", "paste_patches", "covered_vertices"]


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


def photometric_jitter(
    image: torch.Tensor, generator: torch.Generator, params: PhotometricJitter = PhotometricJitter()
) -> torch.Tensor:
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


@dataclass(frozen=True)
class OccluderPatches:
    """Settings of :func:`paste_patches`: 1 to ``max_patches`` patches that together cover
    ``U(min_cover, max_cover)`` of the object box's area (before they overlap each other
    or leave the image), each a rectangle or an ellipse with aspect ratio (width /
    height) in ``[1 / max_aspect, max_aspect]``, cut from the source where it shows the
    least of the source's object among ``source_tries`` positions (see ``source_box``)."""

    max_patches: int = 2
    min_cover: float = 0.2
    max_cover: float = 0.6
    max_aspect: float = 2.0
    source_tries: int = 8


def paste_patches(
    image: torch.Tensor,
    box,
    source: torch.Tensor,
    generator: torch.Generator,
    params: OccluderPatches = OccluderPatches(),
    source_box=None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Paste patches of ``source`` over the object box of ``image``.

    Args:
        image: (3, H, W) float, the training image.
        box: ``[x1, y1, x2, y2]`` the object box in ``image``'s pixels (may reach outside).
        source: (3, Hs, Ws) the image the patches are cut from (each patch from its own
            uniform position; a patch larger than ``source`` is clipped to it).
        generator: all randomness (deterministic for a given state).
        params: sizes and shapes of the patches.
        source_box: ``[x1, y1, x2, y2]``, the object box of ``source``, or None. When
            given, each patch is cut from the one of ``params.source_tries`` uniform
            positions that overlaps this box least, so that patches show background
            rather than another object of the category.

    Returns:
        ``(patched, covered)``: the patched copy of ``image`` and a (H, W) bool map of the
        pixels that now show ``source``.
    """
    if image.dim() != 3 or source.dim() != 3 or image.shape[0] != source.shape[0]:
        raise ValueError(f"expected images (C, H, W) with equal C; got {tuple(image.shape)} and {tuple(source.shape)}")
    _, H, W = image.shape
    _, Hs, Ws = source.shape
    x1, y1, x2, y2 = (float(v) for v in box)
    x1, x2 = max(0.0, x1), min(float(W), x2)
    y1, y2 = max(0.0, y1), min(float(H), y2)
    out = image.clone()
    covered = torch.zeros(H, W, dtype=torch.bool)
    if x2 - x1 < 1 or y2 - y1 < 1:
        return out, covered
    n = 1 + int(torch.randint(params.max_patches, (), generator=generator))
    area = _uniform(generator, params.min_cover, params.max_cover) * (x2 - x1) * (y2 - y1) / n
    for _ in range(n):
        aspect = params.max_aspect ** _uniform(generator, -1.0, 1.0)
        ellipse = float(torch.rand((), generator=generator)) < 0.5
        # The ellipse inscribed in its bounding box fills pi/4 of it: sides sqrt(4/pi) longer keep the area.
        grow = (4.0 / torch.pi) ** 0.5 if ellipse else 1.0
        pw = min(W, Ws, max(2, int(round(grow * (area * aspect) ** 0.5))))
        ph = min(H, Hs, max(2, int(round(grow * (area / aspect) ** 0.5))))
        cx, cy = _uniform(generator, x1, x2), _uniform(generator, y1, y2)
        px0 = min(max(0, int(round(cx - pw / 2))), W - pw)
        py0 = min(max(0, int(round(cy - ph / 2))), H - ph)
        sx0, sy0 = _source_corner(Ws, Hs, pw, ph, source_box, params.source_tries, generator)
        if ellipse:
            yy = (torch.arange(ph, dtype=torch.float32) + 0.5 - ph / 2) / (ph / 2)
            xx = (torch.arange(pw, dtype=torch.float32) + 0.5 - pw / 2) / (pw / 2)
            shape = yy[:, None] ** 2 + xx[None, :] ** 2 <= 1.0
        else:
            shape = torch.ones(ph, pw, dtype=torch.bool)
        region = out[:, py0 : py0 + ph, px0 : px0 + pw]
        region[:, shape] = source[:, sy0 : sy0 + ph, sx0 : sx0 + pw][:, shape].to(out.dtype)
        covered[py0 : py0 + ph, px0 : px0 + pw] |= shape
    return out, covered


def _source_corner(
    Ws: int, Hs: int, pw: int, ph: int, source_box, tries: int, generator: torch.Generator
) -> tuple[int, int]:
    """Top-left corner in the source of a ``pw x ph`` patch: uniform, or the candidate
    (of ``tries`` uniform ones) that overlaps ``source_box`` least (the first on ties)."""
    xs = torch.randint(Ws - pw + 1, (tries if source_box is not None else 1,), generator=generator)
    ys = torch.randint(Hs - ph + 1, (len(xs),), generator=generator)
    if source_box is None:
        return int(xs[0]), int(ys[0])
    bx1, by1, bx2, by2 = (float(v) for v in source_box)
    ox = (torch.minimum(xs + pw, torch.tensor(bx2)) - torch.maximum(xs.double(), torch.tensor(bx1))).clamp(min=0)
    oy = (torch.minimum(ys + ph, torch.tensor(by2)) - torch.maximum(ys.double(), torch.tensor(by1))).clamp(min=0)
    best = int(torch.argmin(ox * oy))
    return int(xs[best]), int(ys[best])


def covered_vertices(vertices_2d: torch.Tensor, covered: torch.Tensor) -> torch.Tensor:
    """(V,) bool: vertex ``v`` (pixel position ``vertices_2d[v] = (x, y)``) lies on a
    covered pixel of ``covered`` (H, W); vertices outside the image are not covered."""
    H, W = covered.shape
    xy = torch.floor(vertices_2d.to(torch.float64)).long()
    x, y = xy[:, 0], xy[:, 1]
    inside = (x >= 0) & (x < W) & (y >= 0) & (y < H)
    hit = torch.zeros(vertices_2d.shape[0], dtype=torch.bool)
    hit[inside] = covered[y[inside], x[inside]]
    return hit
