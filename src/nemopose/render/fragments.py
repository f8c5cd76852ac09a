"""Fragments: what the rasterizer says about every pixel, and the differentiable part.

The discrete decision (which face is closest at a pixel) comes from one of the kernels
in ``kernels.py`` and has no gradient. The continuous part (barycentrics, depth) is
differentiable with respect to the screen-space vertices, so gradients reach vertex
positions and camera parameters: on the torch path by autograd through
:func:`barycentric_and_depth`, on the CPU path by the kernel's hand-written backward
(the same function, checked against the torch path and the oracle in the tests).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .interp import interpolate_channels_first as interpolate_attributes
from .kernels import bary_depth_backward_numba

__all__ = [
    "Fragments",
    "fragments_from_kernel",
    "fragments_from_pix_to_face",
    "interpolate",
    "interpolate_channels_first",
    "pixel_centers",
]


@dataclass(frozen=True)
class Fragments:
    """Per-pixel rasterization output for B images of H x W pixels.

    Attributes:
        pix_to_face: (B, H, W) int64. ``pix_to_face[b, i, j] = f`` means face ``f`` (a row
            of the ``faces`` passed to the rasterizer) is the closest face at the centre
            of pixel row ``i``, column ``j`` of image ``b``; ``-1`` where no face covers it.
        bary: (B, H, W, 3) perspective-correct barycentric weights of the three corners
            ``faces[f, 0..2]`` at the pixel centre; zero where empty. Differentiable.
        depth: (B, H, W) depth (``-z_cam``) of the surface at the pixel centre; zero where
            empty. Differentiable.
    """

    pix_to_face: torch.Tensor
    bary: torch.Tensor
    depth: torch.Tensor

    @property
    def mask(self) -> torch.Tensor:
        """(B, H, W) bool, True where a face covers the pixel."""
        return self.pix_to_face >= 0


def pixel_centers(height: int, width: int, dtype=torch.float32, device=None):
    """Pixel-centre coordinates: x (W,) = j + 0.5 and y (H,) = i + 0.5."""
    x = torch.arange(width, dtype=dtype, device=device) + 0.5
    y = torch.arange(height, dtype=dtype, device=device) + 0.5
    return x, y


def barycentric_and_depth(tri: torch.Tensor, px: torch.Tensor, py: torch.Tensor):
    """Perspective-correct barycentrics and depth of points inside screen triangles.

    Args:
        tri: (..., 3, 3) triangle corners, each ``(x_pix, y_pix, depth)``.
        px, py: (...) pixel coordinates of the sample points.
    Returns:
        bary (..., 3), depth (...), screen-space weights (..., 3) (for coverage tests).
    """
    x0, y0, z0 = tri[..., 0, 0], tri[..., 0, 1], tri[..., 0, 2]
    x1, y1, z1 = tri[..., 1, 0], tri[..., 1, 1], tri[..., 1, 2]
    x2, y2, z2 = tri[..., 2, 0], tri[..., 2, 1], tri[..., 2, 2]
    # Edge function E(a, b, p) = (p - a) x (b - a); the weight of a corner is the edge
    # function of the opposite edge over the signed area (either winding works).
    area = (x2 - x0) * (y1 - y0) - (y2 - y0) * (x1 - x0)
    e0 = (px - x1) * (y2 - y1) - (py - y1) * (x2 - x1)
    e1 = (px - x2) * (y0 - y2) - (py - y2) * (x0 - x2)
    e2 = (px - x0) * (y1 - y0) - (py - y0) * (x1 - x0)
    screen = torch.stack([e0, e1, e2], dim=-1) / area[..., None]
    inv_depth = screen / torch.stack([z0, z1, z2], dim=-1)
    inv_z = inv_depth.sum(-1)
    bary = inv_depth / inv_z[..., None]
    return bary, 1.0 / inv_z, screen


def _covered_pixels(pix_to_face: torch.Tensor):
    """Linear index, image, row and column of every covered pixel, each (P,)."""
    B, H, W = pix_to_face.shape
    flat = pix_to_face.reshape(-1)
    covered = torch.nonzero(flat >= 0).squeeze(1)
    b = torch.div(covered, H * W, rounding_mode="floor")
    rem = covered - b * (H * W)
    i = torch.div(rem, W, rounding_mode="floor")
    return covered, b, i, rem - i * W


def _bary_depth_covered(pix_to_face, points_pix, faces):
    """Differentiable (P, 3) barycentrics and (P,) depth at the covered pixels."""
    covered, b, i, j = _covered_pixels(pix_to_face)
    face = pix_to_face.reshape(-1)[covered]
    tri = points_pix[b[:, None], faces[face]]  # (P, 3, 3)
    bary_p, depth_p, _ = barycentric_and_depth(tri, j.to(tri.dtype) + 0.5, i.to(tri.dtype) + 0.5)
    return covered, bary_p, depth_p


def fragments_from_pix_to_face(pix_to_face: torch.Tensor, points_pix: torch.Tensor, faces: torch.Tensor) -> Fragments:
    """Differentiable barycentrics and depth for a given face selection (any device).

    Args:
        pix_to_face: (B, H, W) int64 from a kernel (-1 = empty).
        points_pix: (B, V, 3) vertices as ``(x_pix, y_pix, depth)``.
        faces: (F, 3) int64.
    """
    B, H, W = pix_to_face.shape
    covered, bary_p, depth_p = _bary_depth_covered(pix_to_face, points_pix, faces)
    bary = torch.zeros(B * H * W, 3, dtype=points_pix.dtype, device=points_pix.device)
    depth = torch.zeros(B * H * W, dtype=points_pix.dtype, device=points_pix.device)
    bary = bary.index_put((covered,), bary_p)
    depth = depth.index_put((covered,), depth_p)
    return Fragments(pix_to_face, bary.reshape(B, H, W, 3), depth.reshape(B, H, W))


class _BaryDepthFromKernel(torch.autograd.Function):
    """Barycentrics and depth computed by the CPU kernel in the forward pass, with the
    kernel's hand-written backward (the gradient of :func:`barycentric_and_depth` at
    the covered pixels; the tests hold it against the torch path and the oracle)."""

    @staticmethod
    def forward(ctx, points_pix, faces, pix_to_face, bary, depth):
        ctx.set_materialize_grads(False)  # an unused depth gives None, not a zero tensor
        ctx.save_for_backward(points_pix, faces, pix_to_face)
        return bary.to(points_pix.dtype), depth.to(points_pix.dtype)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_bary, grad_depth):
        points_pix, faces, pix_to_face = ctx.saved_tensors
        if grad_bary is None and grad_depth is None:
            return None, None, None, None, None
        return bary_depth_backward_numba(points_pix, faces, pix_to_face, grad_bary, grad_depth), None, None, None, None


def fragments_from_kernel(points_pix, faces, pix_to_face, bary, depth) -> Fragments:
    """Wrap kernel outputs so that ``bary`` and ``depth`` carry gradients to ``points_pix``."""
    if points_pix.requires_grad:
        bary, depth = _BaryDepthFromKernel.apply(points_pix, faces, pix_to_face, bary, depth)
    else:
        bary, depth = bary.to(points_pix.dtype), depth.to(points_pix.dtype)
    return Fragments(pix_to_face, bary, depth)


def interpolate(
    fragments: Fragments, faces: torch.Tensor, vertex_attributes: torch.Tensor, backend: str = "auto"
) -> torch.Tensor:
    """Barycentric interpolation of per-vertex attributes.

    Args:
        fragments: from :func:`nemopose.render.rasterize`.
        faces: (F, 3) the faces that were rasterized.
        vertex_attributes: (V, D) shared by the batch, or (B, V, D).
        backend: "auto" (numba kernels for CPU tensors), "numba" or "torch".
    Returns:
        (B, H, W, D), zero where no face covers the pixel (a view of the channels-first
        (B, D, H, W) result of :func:`interpolate_channels_first`).
    """
    return interpolate_channels_first(fragments, faces, vertex_attributes, backend).permute(0, 2, 3, 1)


def interpolate_channels_first(
    fragments: Fragments, faces: torch.Tensor, vertex_attributes: torch.Tensor, backend: str = "auto"
) -> torch.Tensor:
    """As :func:`interpolate`, but returns (B, D, H, W), the layout of feature maps."""
    p2f = fragments.pix_to_face
    B, H, W = p2f.shape
    if vertex_attributes.dim() == 3:
        if vertex_attributes.shape[0] != B:
            raise ValueError(f"expected vertex_attributes of shape ({B}, V, D); got {tuple(vertex_attributes.shape)}")
        verts_per_image = vertex_attributes.shape[1]
        table = vertex_attributes.reshape(-1, vertex_attributes.shape[-1])
    elif vertex_attributes.dim() == 2:
        verts_per_image, table = 0, vertex_attributes
    else:
        raise ValueError(
            f"expected vertex_attributes of shape (V, D) or (B, V, D); got {tuple(vertex_attributes.shape)}"
        )
    out = interpolate_attributes(
        p2f.reshape(B, H * W), fragments.bary.reshape(B, H * W, 3), faces, table, verts_per_image, backend=backend
    )
    return out.reshape(B, -1, H, W)
