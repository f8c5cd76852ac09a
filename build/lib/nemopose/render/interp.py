"""Interpolation of per-vertex attributes at pixels (the bandwidth-heavy part).

Two implementations with identical results:

* ``_interpolate_torch``: plain torch indexing over the covered pixels; any device,
  autograd for free.
* ``_InterpolateNumba``: CPU kernels (numba, parallel over pixels) with a hand-written
  backward. They write every output element once (zeros where empty) and avoid the
  (P, 3, D) temporaries of the torch version: with D = 128 features for ~10^5 pixels
  this is where the time goes.
"""

from __future__ import annotations

import numba
import torch

__all__ = ["interpolate_pixels"]


@numba.njit(parallel=True, cache=True)
def _forward_kernel(pix_to_face, bary, faces, table, verts_per_image, pixels_per_image, out):
    n_pixels = pix_to_face.shape[0]
    D = table.shape[1]
    for n in numba.prange(n_pixels):
        f = pix_to_face[n]
        if f < 0:
            for d in range(D):
                out[n, d] = 0.0
            continue
        offset = (n // pixels_per_image) * verts_per_image
        c0, c1, c2 = faces[f, 0] + offset, faces[f, 1] + offset, faces[f, 2] + offset
        w0, w1, w2 = bary[n, 0], bary[n, 1], bary[n, 2]
        for d in range(D):
            out[n, d] = w0 * table[c0, d] + w1 * table[c1, d] + w2 * table[c2, d]


@numba.njit(parallel=True, cache=True)
def _backward_bary_kernel(pix_to_face, faces, table, verts_per_image, pixels_per_image, grad_out, grad_bary):
    n_pixels = pix_to_face.shape[0]
    D = table.shape[1]
    for n in numba.prange(n_pixels):
        f = pix_to_face[n]
        if f < 0:
            grad_bary[n, 0] = 0.0
            grad_bary[n, 1] = 0.0
            grad_bary[n, 2] = 0.0
            continue
        offset = (n // pixels_per_image) * verts_per_image
        for k in range(3):
            c = faces[f, k] + offset
            acc = 0.0
            for d in range(D):
                acc += grad_out[n, d] * table[c, d]
            grad_bary[n, k] = acc


@numba.njit(parallel=True, cache=True)
def _backward_table_kernel(pix_to_face, bary, faces, verts_per_image, pixels_per_image, grad_out, grad_table, n_chunks):
    # Columns are split into chunks, one per parallel task, so no two tasks write the
    # same element (a vertex is shared by many pixels).
    n_pixels = pix_to_face.shape[0]
    D = grad_out.shape[1]
    chunk = (D + n_chunks - 1) // n_chunks
    for t in numba.prange(n_chunks):
        d0 = t * chunk
        d1 = min(D, d0 + chunk)
        for n in range(n_pixels):
            f = pix_to_face[n]
            if f < 0:
                continue
            offset = (n // pixels_per_image) * verts_per_image
            for k in range(3):
                c = faces[f, k] + offset
                w = bary[n, k]
                for d in range(d0, d1):
                    grad_table[c, d] += w * grad_out[n, d]


def _interpolate_torch(pix_to_face, bary, faces, table, verts_per_image, pixels_per_image):
    covered = torch.nonzero(pix_to_face >= 0).squeeze(1)
    corners = faces[pix_to_face[covered]]
    if verts_per_image:
        corners = corners + (torch.div(covered, pixels_per_image, rounding_mode="floor") * verts_per_image)[:, None]
    w = bary[covered]
    values = w[:, 0:1] * table[corners[:, 0]] + w[:, 1:2] * table[corners[:, 1]] + w[:, 2:3] * table[corners[:, 2]]
    out = torch.zeros(pix_to_face.shape[0], table.shape[1], dtype=values.dtype, device=values.device)
    return out.index_put((covered,), values)


class _InterpolateNumba(torch.autograd.Function):
    @staticmethod
    def forward(ctx, pix_to_face, bary, faces, table, verts_per_image, pixels_per_image):
        dtype = torch.promote_types(bary.dtype, table.dtype)
        bary_c = bary.detach().to(dtype).contiguous()
        table_c = table.detach().to(dtype).contiguous()
        out = torch.empty(pix_to_face.shape[0], table.shape[1], dtype=dtype)
        args = (verts_per_image, pixels_per_image)
        _forward_kernel(pix_to_face.numpy(), bary_c.numpy(), faces.numpy(), table_c.numpy(), *args, out.numpy())
        ctx.save_for_backward(pix_to_face, bary_c, faces, table_c)
        ctx.args = args
        ctx.dtypes = (bary.dtype, table.dtype)
        return out

    @staticmethod
    def backward(ctx, grad_out):
        pix_to_face, bary, faces, table = ctx.saved_tensors
        grad_out = grad_out.to(table.dtype)
        if grad_out.stride(-1) != 1:
            grad_out = grad_out.contiguous()
        grad_bary = grad_table = None
        if ctx.needs_input_grad[1]:
            grad_bary = torch.empty_like(bary)
            _backward_bary_kernel(
                pix_to_face.numpy(), faces.numpy(), table.numpy(), *ctx.args, grad_out.numpy(), grad_bary.numpy()
            )
            grad_bary = grad_bary.to(ctx.dtypes[0])
        if ctx.needs_input_grad[3]:
            grad_table = torch.zeros_like(table)
            n_chunks = max(1, min(numba.get_num_threads(), table.shape[1]))
            _backward_table_kernel(
                pix_to_face.numpy(), bary.numpy(), faces.numpy(), *ctx.args, grad_out.numpy(), grad_table.numpy(), n_chunks
            )
            grad_table = grad_table.to(ctx.dtypes[1])
        return None, grad_bary, None, grad_table, None, None


def interpolate_pixels(
    pix_to_face: torch.Tensor,
    bary: torch.Tensor,
    faces: torch.Tensor,
    table: torch.Tensor,
    verts_per_image: int = 0,
    pixels_per_image: int = 1,
    backend: str = "auto",
) -> torch.Tensor:
    """``out[n] = sum_k bary[n, k] * table[faces[pix_to_face[n], k] + offset(n)]``, 0 if empty.

    Args:
        pix_to_face: (N,) int64 over all pixels of the batch, -1 = empty.
        bary: (N, 3) weights.
        faces: (F, 3) int64.
        table: (V, D) attributes, or (B * V, D) per-image tables with
            ``verts_per_image = V`` (then ``offset(n) = (n // pixels_per_image) * V``).
        backend: "auto" (numba for CPU float tensors, torch otherwise), "numba", "torch".
    Returns:
        (N, D)
    """
    on_cpu = all(t.device.type == "cpu" for t in (pix_to_face, bary, table))
    floating = table.dtype in (torch.float32, torch.float64) and bary.dtype in (torch.float32, torch.float64)
    if backend == "auto":
        backend = "numba" if on_cpu and floating else "torch"
    if backend == "torch":
        return _interpolate_torch(pix_to_face, bary, faces, table, verts_per_image, pixels_per_image)
    if backend != "numba":
        raise ValueError(f"unknown interpolation backend {backend!r}; expected 'auto', 'numba' or 'torch'")
    if not (on_cpu and floating):
        raise ValueError("the numba interpolation backend needs float32/float64 CPU tensors")
    return _InterpolateNumba.apply(
        pix_to_face.contiguous(), bary, faces.contiguous(), table, int(verts_per_image), int(pixels_per_image)
    )
