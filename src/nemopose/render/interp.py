"""Interpolation of per-vertex attributes at pixels (the bandwidth-heavy part).

The output is channels-first, ``(B, D, P)`` for ``P = H * W`` pixels, because that is
the layout of the feature maps it is compared with: upstream gradients then arrive
contiguous and no (B, D, H, W) copy is made in either direction.

Two implementations with identical results:

* ``_interpolate_torch``: plain torch indexing over the covered pixels; any device,
  autograd for free.
* ``_InterpolateNumba``: CPU kernels (numba) with a hand-written backward that makes
  one pass over the upstream gradient for both the barycentric and the attribute
  gradient. With D = 128 features for ~10^5 pixels this is where the time goes.
"""

from __future__ import annotations

import numba
import numpy as np
import torch

from .threads import with_torch_threads

__all__ = ["interpolate_channels_first"]


# Pixels are processed in tiles: attributes are combined pixel-major (contiguous rows of
# the (V, D) table, which vectorises), and the tile is transposed on its way to or from
# the channels-first (B, D, P) array, _BLOCK channels at a time (one AVX2 register of
# float32; measured fastest of 4/8/16, and ~30 % faster than a plain column-by-column
# transpose).
_TILE = 128
_BLOCK = 8
# Reassociation lets LLVM vectorise the per-pixel dot products over the D channels (sums
# in another order: differences at the last bits); no NaN/inf assumptions are made.
_FASTMATH = {"reassoc", "contract"}


@numba.njit(inline="always")
def _corners(pix_to_face, faces, verts_per_image, b, p):
    # The three attribute rows of the face drawn at pixel p of image b; c0 = -1 when empty.
    f = pix_to_face[b, p]
    if f < 0:
        return -1, -1, -1
    offset = b * verts_per_image
    return faces[f, 0] + offset, faces[f, 1] + offset, faces[f, 2] + offset


@numba.njit(parallel=True, cache=True, fastmath=_FASTMATH)
def _forward_kernel(pix_to_face, faces, verts_per_image, bary, table, n_pchunks, out):
    # One task per (image, chunk of pixels); each writes its own out[b, :, p0:p1].
    B, P = pix_to_face.shape
    D = table.shape[1]
    chunk = (P + n_pchunks - 1) // n_pchunks
    full = D - D % _BLOCK  # channels moved in whole blocks; the rest one by one
    for task in numba.prange(B * n_pchunks):
        b = task // n_pchunks
        p0 = (task % n_pchunks) * chunk
        p1 = min(P, p0 + chunk)
        tile = np.empty((_TILE, D), dtype=out.dtype)
        for t0 in range(p0, p1, _TILE):
            n = min(_TILE, p1 - t0)
            for q in range(n):
                c0, c1, c2 = _corners(pix_to_face, faces, verts_per_image, b, t0 + q)
                if c0 < 0:
                    for d in range(D):
                        tile[q, d] = 0.0
                    continue
                w0, w1, w2 = bary[b, t0 + q, 0], bary[b, t0 + q, 1], bary[b, t0 + q, 2]
                for d in range(D):
                    tile[q, d] = w0 * table[c0, d] + w1 * table[c1, d] + w2 * table[c2, d]
            for d0 in range(0, full, _BLOCK):
                for q in range(n):
                    for d in range(_BLOCK):  # a constant trip count: unrolled and vectorised
                        out[b, d0 + d, t0 + q] = tile[q, d0 + d]
            for q in range(n):
                for d in range(full, D):
                    out[b, d, t0 + q] = tile[q, d]


@numba.njit(parallel=True, cache=True, fastmath=_FASTMATH)
def _backward_kernel(
    pix_to_face,
    faces,
    verts_per_image,
    bary,
    table,
    grad_out,
    n_pchunks,
    n_slots,
    want_bary,
    want_table,
    grad_bary,
    grad_table,
):
    # Work items are (image, chunk of pixels), dealt round-robin to ``n_slots`` parallel
    # slots; slot s adds attribute gradients into its own grad_table[s], so no two
    # threads add into the same element and the sum order is fixed (deterministic).
    B, P = pix_to_face.shape
    D = table.shape[1]
    chunk = (P + n_pchunks - 1) // n_pchunks
    full = D - D % _BLOCK  # channels moved in whole blocks; the rest one by one
    n_items = B * n_pchunks
    for s in numba.prange(n_slots):
        acc = grad_table[s]
        tile = np.empty((_TILE, D), dtype=grad_out.dtype)
        for item in range(s, n_items, n_slots):
            b = item // n_pchunks
            p0 = (item % n_pchunks) * chunk
            p1 = min(P, p0 + chunk)
            for t0 in range(p0, p1, _TILE):
                n = min(_TILE, p1 - t0)
                for d0 in range(0, full, _BLOCK):
                    for q in range(n):
                        for d in range(_BLOCK):
                            tile[q, d0 + d] = grad_out[b, d0 + d, t0 + q]
                for q in range(n):
                    for d in range(full, D):
                        tile[q, d] = grad_out[b, d, t0 + q]
                for q in range(n):
                    p = t0 + q
                    c0, c1, c2 = _corners(pix_to_face, faces, verts_per_image, b, p)
                    if c0 < 0:
                        if want_bary:
                            grad_bary[b, p, 0] = 0.0
                            grad_bary[b, p, 1] = 0.0
                            grad_bary[b, p, 2] = 0.0
                        continue
                    if want_bary:
                        g0 = g1 = g2 = 0.0
                        for d in range(D):
                            g = tile[q, d]
                            g0 += g * table[c0, d]
                            g1 += g * table[c1, d]
                            g2 += g * table[c2, d]
                        grad_bary[b, p, 0] = g0
                        grad_bary[b, p, 1] = g1
                        grad_bary[b, p, 2] = g2
                    if want_table:
                        w0, w1, w2 = bary[b, p, 0], bary[b, p, 1], bary[b, p, 2]
                        for d in range(D):
                            g = tile[q, d]
                            acc[c0, d] += w0 * g
                            acc[c1, d] += w1 * g
                            acc[c2, d] += w2 * g


def _empty_cpu(shape, dtype: torch.dtype) -> torch.Tensor:
    """An uninitialised CPU tensor whose memory comes from NumPy.

    Why: NumPy asks Linux for transparent huge pages on large arrays (``madvise``) and
    torch's CPU allocator does not (unless ``THP_MEM_ALLOC_ENABLE=1``). A B = 144 feature
    render is 200 MB of fresh memory, and first-touch faults on 4 KiB pages cost more than
    computing it: measured 57 ms against 18 ms to allocate and fill it on 2 cores.
    """
    np_dtype = np.float32 if dtype == torch.float32 else np.float64
    return torch.from_numpy(np.empty(shape, dtype=np_dtype))


def _interpolate_torch(pix_to_face, bary, faces, table, verts_per_image):
    B, P = pix_to_face.shape
    flat = pix_to_face.reshape(-1)
    covered = torch.nonzero(flat >= 0).squeeze(1)
    corners = faces[flat[covered]]
    if verts_per_image:
        corners = corners + (torch.div(covered, P, rounding_mode="floor") * verts_per_image)[:, None]
    w = bary.reshape(-1, 3)[covered]
    values = w[:, 0:1] * table[corners[:, 0]] + w[:, 1:2] * table[corners[:, 1]] + w[:, 2:3] * table[corners[:, 2]]
    out = torch.zeros(B * P, table.shape[1], dtype=values.dtype, device=values.device)
    return out.index_put((covered,), values).reshape(B, P, -1).permute(0, 2, 1)


class _InterpolateNumba(torch.autograd.Function):
    @staticmethod
    @with_torch_threads
    def forward(ctx, pix_to_face, bary, faces, table, verts_per_image):
        B, P = pix_to_face.shape
        dtype = torch.promote_types(bary.dtype, table.dtype)
        bary_c = bary.detach().to(dtype).contiguous()
        table_c = table.detach().to(dtype).contiguous()
        D = table_c.shape[1]
        out = _empty_cpu((B, D, P), dtype)
        n_pchunks = max(1, -(-numba.get_num_threads() // max(B, 1)))
        if B and P and D:
            _forward_kernel(
                pix_to_face.numpy(),
                faces.numpy(),
                verts_per_image,
                bary_c.numpy(),
                table_c.numpy(),
                n_pchunks,
                out.numpy(),
            )
        ctx.save_for_backward(pix_to_face, faces, bary_c, table_c)
        ctx.verts_per_image = verts_per_image
        ctx.dtypes = (bary.dtype, table.dtype)
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    @with_torch_threads
    def backward(ctx, grad_out):
        pix_to_face, faces, bary, table = ctx.saved_tensors
        want_bary, want_table = bool(ctx.needs_input_grad[1]), bool(ctx.needs_input_grad[3])
        if not (want_bary or want_table):
            return None, None, None, None, None
        B, P = pix_to_face.shape
        V, D = table.shape
        grad_out = grad_out.to(table.dtype).contiguous()
        # Per-image tables: each image owns its rows, so work items are whole images and all
        # slots can add into one shared table (a stride-0 view) without ever colliding.
        per_image = ctx.verts_per_image > 0
        n_pchunks = 1 if per_image else max(1, -(-numba.get_num_threads() // max(B, 1)))
        n_slots = max(1, min(numba.get_num_threads(), B * n_pchunks))
        rows = n_slots if want_table and not per_image else 1
        grad_table = torch.zeros(rows, V if want_table else 1, D if want_table else 1, dtype=table.dtype)
        table_slots = grad_table.expand(n_slots, -1, -1)
        grad_bary = torch.empty(B, P, 3, dtype=table.dtype) if want_bary else torch.empty(1, 1, 3, dtype=table.dtype)
        if B and P and D:
            _backward_kernel(
                pix_to_face.numpy(),
                faces.numpy(),
                ctx.verts_per_image,
                bary.numpy(),
                table.numpy(),
                grad_out.numpy(),
                n_pchunks,
                n_slots,
                want_bary,
                want_table,
                grad_bary.numpy(),
                table_slots.numpy(),
            )
        gb = grad_bary.to(ctx.dtypes[0]) if want_bary else None
        gt = grad_table.sum(0).to(ctx.dtypes[1]) if want_table else None
        return None, gb, None, gt, None


def interpolate_channels_first(
    pix_to_face: torch.Tensor,
    bary: torch.Tensor,
    faces: torch.Tensor,
    table: torch.Tensor,
    verts_per_image: int = 0,
    backend: str = "auto",
) -> torch.Tensor:
    """``out[b, :, p] = sum_k bary[b, p, k] * table[faces[pix_to_face[b, p], k] + b * verts_per_image]``.

    Args:
        pix_to_face: (B, P) int64, -1 = empty (the output is 0 there).
        bary: (B, P, 3) weights.
        faces: (F, 3) int64.
        table: (V, D) attributes shared by the batch, or (B * V, D) per-image tables
            with ``verts_per_image = V``.
        backend: "auto" (numba for CPU float tensors, torch otherwise), "numba", "torch".
    Returns:
        (B, D, P); differentiable with respect to ``bary`` and ``table``.
    """
    if table.device != pix_to_face.device or bary.device != pix_to_face.device:
        raise ValueError(
            f"vertex attributes are on {table.device} and barycentrics on {bary.device}, but the fragments are on "
            f"{pix_to_face.device}; move them to one device"
        )
    faces = faces.to(pix_to_face.device)  # like rasterize, accept the mesh's faces wherever they are
    on_cpu = pix_to_face.device.type == "cpu"
    floating = table.dtype in (torch.float32, torch.float64) and bary.dtype in (torch.float32, torch.float64)
    if backend == "auto":
        backend = "numba" if on_cpu and floating else "torch"
    if backend == "torch":
        return _interpolate_torch(pix_to_face, bary, faces, table, verts_per_image)
    if backend != "numba":
        raise ValueError(f"unknown interpolation backend {backend!r}; expected 'auto', 'numba' or 'torch'")
    if not (on_cpu and floating):
        raise ValueError("the numba interpolation backend needs float32/float64 CPU tensors")
    return _InterpolateNumba.apply(pix_to_face.contiguous(), bary, faces.contiguous(), table, int(verts_per_image))
