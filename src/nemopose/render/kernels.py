"""Face selection kernels: which face is closest at each pixel centre (no gradients).

All kernels agree on the rules, so they can stand in for one another:

* pixel ``(i, j)`` is sampled at ``(x, y) = (j + 0.5, i + 0.5)``;
* a face covers a sample when its three screen-space weights are all ``>= 0``
  (inclusive edges, either winding; zero-area faces cover nothing);
* a face with any corner at ``depth < znear`` is culled whole;
* the smallest perspective-correct depth wins; on equal depth the lower face index.

``select_faces_numba`` is the CPU fast path, ``select_faces_torch`` the device-agnostic
fallback (used on CUDA). ``nemopose.render.reference`` holds the slow oracle.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch

from .threads import with_torch_threads

__all__ = ["bary_depth_backward_numba", "rasterize_numba", "select_faces_numba", "select_faces_torch"]


@numba.njit(inline="always", cache=True)
def _triangle(points, faces, b, f):
    """Vertex indices and (x, y, depth) corners of face ``f`` in image ``b``."""
    i0, i1, i2 = faces[f, 0], faces[f, 1], faces[f, 2]
    return (
        i0,
        i1,
        i2,
        points[b, i0, 0],
        points[b, i0, 1],
        points[b, i0, 2],
        points[b, i1, 0],
        points[b, i1, 1],
        points[b, i1, 2],
        points[b, i2, 0],
        points[b, i2, 1],
        points[b, i2, 2],
    )


@numba.njit(parallel=True, cache=True)
def _zbuffer_kernel(points, faces, face_start, face_end, znear, n_bands, pix_to_face, zbuf, bary):
    B, H, W = pix_to_face.shape
    band_height = (H + n_bands - 1) // n_bands
    # One task per (image, band of rows): tasks never write the same pixel.
    for task in numba.prange(B * n_bands):
        b = task // n_bands
        row0 = (task % n_bands) * band_height
        row1 = min(H, row0 + band_height)
        for f in range(face_start[b], face_end[b]):
            i0, i1, i2, x0, y0, z0, x1, y1, z1, x2, y2, z2 = _triangle(points, faces, b, f)
            if z0 < znear or z1 < znear or z2 < znear:
                continue
            area = (x2 - x0) * (y1 - y0) - (y2 - y0) * (x1 - x0)
            if area == 0.0 or not math.isfinite(area):
                continue
            # pixel j is sampled at j + 0.5, so j in [ceil(min - 0.5), floor(max - 0.5)]
            jmin = max(0, int(math.ceil(min(x0, x1, x2) - 0.5)))
            jmax = min(W - 1, int(math.floor(max(x0, x1, x2) - 0.5)))
            imin = max(row0, int(math.ceil(min(y0, y1, y2) - 0.5)))
            imax = min(row1 - 1, int(math.floor(max(y0, y1, y2) - 0.5)))
            if jmin > jmax or imin > imax:
                continue
            inv_area = 1.0 / area
            for i in range(imin, imax + 1):
                py = i + 0.5
                for j in range(jmin, jmax + 1):
                    px = j + 0.5
                    w0 = ((px - x1) * (y2 - y1) - (py - y1) * (x2 - x1)) * inv_area
                    w1 = ((px - x2) * (y0 - y2) - (py - y2) * (x0 - x2)) * inv_area
                    w2 = ((px - x0) * (y1 - y0) - (py - y0) * (x1 - x0)) * inv_area
                    if w0 >= 0.0 and w1 >= 0.0 and w2 >= 0.0:
                        z = 1.0 / (w0 / z0 + w1 / z1 + w2 / z2)
                        if z < zbuf[b, i, j]:
                            zbuf[b, i, j] = z
                            pix_to_face[b, i, j] = f
        # perspective-correct barycentrics of the winning faces; zeros where empty
        for i in range(row0, row1):
            py = i + 0.5
            for j in range(W):
                f = pix_to_face[b, i, j]
                if f < 0:
                    zbuf[b, i, j] = 0.0
                    bary[b, i, j, 0] = 0.0
                    bary[b, i, j, 1] = 0.0
                    bary[b, i, j, 2] = 0.0
                    continue
                px = j + 0.5
                i0, i1, i2, x0, y0, z0, x1, y1, z1, x2, y2, z2 = _triangle(points, faces, b, f)
                inv_area = 1.0 / ((x2 - x0) * (y1 - y0) - (y2 - y0) * (x1 - x0))
                w0 = ((px - x1) * (y2 - y1) - (py - y1) * (x2 - x1)) * inv_area
                w1 = ((px - x2) * (y0 - y2) - (py - y2) * (x0 - x2)) * inv_area
                w2 = ((px - x0) * (y1 - y0) - (py - y0) * (x1 - x0)) * inv_area
                z = zbuf[b, i, j]
                bary[b, i, j, 0] = w0 / z0 * z
                bary[b, i, j, 1] = w1 / z1 * z
                bary[b, i, j, 2] = w2 / z2 * z


@numba.njit(parallel=True, cache=True)
def _bary_depth_backward_kernel(points, faces, pix_to_face, grad_bary, grad_depth, want_bary, want_depth, grad_points):
    # The chain rule of the barycentrics and depth above, per covered pixel, written out:
    #   e_k: edge functions, l_k = e_k / area, q_k = l_k / z_k, s = sum q, bary_k = q_k / s,
    #   depth = 1 / s.  Images are independent (grad_points[b] belongs to image b).
    B, H, W = pix_to_face.shape
    for b in numba.prange(B):
        for i in range(H):
            py = i + 0.5
            for j in range(W):
                f = pix_to_face[b, i, j]
                if f < 0:
                    continue
                px = j + 0.5
                i0, i1, i2, x0, y0, z0, x1, y1, z1, x2, y2, z2 = _triangle(points, faces, b, f)
                area = (x2 - x0) * (y1 - y0) - (y2 - y0) * (x1 - x0)
                e0 = (px - x1) * (y2 - y1) - (py - y1) * (x2 - x1)
                e1 = (px - x2) * (y0 - y2) - (py - y2) * (x0 - x2)
                e2 = (px - x0) * (y1 - y0) - (py - y0) * (x1 - x0)
                l0, l1, l2 = e0 / area, e1 / area, e2 / area
                q0, q1, q2 = l0 / z0, l1 / z1, l2 / z2
                depth = 1.0 / (q0 + q1 + q2)
                # d loss / d q_k
                gq0 = gq1 = gq2 = 0.0
                if want_bary:
                    gb0, gb1, gb2 = grad_bary[b, i, j, 0], grad_bary[b, i, j, 1], grad_bary[b, i, j, 2]
                    mean = (gb0 * q0 + gb1 * q1 + gb2 * q2) * depth
                    gq0 = (gb0 - mean) * depth
                    gq1 = (gb1 - mean) * depth
                    gq2 = (gb2 - mean) * depth
                if want_depth:
                    gd = grad_depth[b, i, j] * depth * depth
                    gq0 -= gd
                    gq1 -= gd
                    gq2 -= gd
                gl0, gl1, gl2 = gq0 / z0, gq1 / z1, gq2 / z2
                grad_points[b, i0, 2] -= gq0 * q0 / z0
                grad_points[b, i1, 2] -= gq1 * q1 / z1
                grad_points[b, i2, 2] -= gq2 * q2 / z2
                ge0, ge1, ge2 = gl0 / area, gl1 / area, gl2 / area
                ga = -(gl0 * l0 + gl1 * l1 + gl2 * l2) / area
                # e(a, b) = (px - ax)(by - ay) - (py - ay)(bx - ax): d/dax = py - by,
                # d/day = bx - px, d/dbx = ay - py, d/dby = px - ax.  e0 = e(v1, v2),
                # e1 = e(v2, v0), e2 = e(v0, v1); area = e(v0, v1) at p = v2.
                gx0 = ge1 * (y2 - py) + ge2 * (py - y1) + ga * (y2 - y1)
                gy0 = ge1 * (px - x2) + ge2 * (x1 - px) + ga * (x1 - x2)
                gx1 = ge0 * (py - y2) + ge2 * (y0 - py) + ga * (y0 - y2)
                gy1 = ge0 * (x2 - px) + ge2 * (px - x0) + ga * (x2 - x0)
                gx2 = ge0 * (y1 - py) + ge1 * (py - y0) + ga * (y1 - y0)
                gy2 = ge0 * (px - x1) + ge1 * (x0 - px) + ga * (x0 - x1)
                grad_points[b, i0, 0] += gx0
                grad_points[b, i0, 1] += gy0
                grad_points[b, i1, 0] += gx1
                grad_points[b, i1, 1] += gy1
                grad_points[b, i2, 0] += gx2
                grad_points[b, i2, 1] += gy2


@with_torch_threads
def bary_depth_backward_numba(points_pix, faces, pix_to_face, grad_bary, grad_depth):
    """Gradient of a loss with respect to ``points_pix`` (B, V, 3), given its gradients
    with respect to the kernel's ``bary`` (B, H, W, 3) and ``depth`` (B, H, W) (either
    may be None). The same function as differentiating
    :func:`nemopose.render.fragments.barycentric_and_depth`, in one pass over the pixels."""
    pts = points_pix.detach().to(device="cpu", dtype=torch.float64).contiguous()
    grad_points = torch.zeros_like(pts)
    B, H, W = pix_to_face.shape
    dummy = np.zeros((1, 1, 1, 3))
    # float32 or float64 gradients as they come (the kernel computes in float64 anyway)
    gb = dummy if grad_bary is None else grad_bary.detach().contiguous().numpy()
    gd = dummy[..., 0] if grad_depth is None else grad_depth.detach().contiguous().numpy()
    if B and H and W:
        faces_np = faces.to(device="cpu", dtype=torch.int64).contiguous().numpy()
        _bary_depth_backward_kernel(
            pts.numpy(),
            faces_np,
            pix_to_face.contiguous().numpy(),
            gb,
            gd,
            grad_bary is not None,
            grad_depth is not None,
            grad_points.numpy(),
        )
    return grad_points.to(points_pix.dtype)


def _face_range(face_range: torch.Tensor | None, batch: int, n_faces: int, device="cpu") -> torch.Tensor:
    """(B, 2) int64 ``[start, end)`` of each image's faces, on ``device``."""
    if face_range is None:
        fr = torch.zeros(batch, 2, dtype=torch.int64, device=device)
        fr[:, 1] = n_faces
        return fr
    return face_range.to(device=device, dtype=torch.int64)


@with_torch_threads
def rasterize_numba(points_pix, faces, image_size, face_range=None, znear=1e-3):
    """CPU fast path: face selection, barycentrics and depth in one kernel (no autograd).

    Arguments as :func:`nemopose.render.rasterize`. Returns ``pix_to_face`` (B, H, W)
    int64, ``bary`` (B, H, W, 3) in the dtype of ``points_pix`` (float32 or float64;
    computed in float64) and ``depth`` (B, H, W) in float64.
    """
    H, W = image_size
    B = points_pix.shape[0]
    pts = points_pix.detach().to(device="cpu", dtype=torch.float64).contiguous().numpy()
    fcs = faces.to(device="cpu", dtype=torch.int64).contiguous().numpy()
    fr = _face_range(face_range, B, faces.shape[0]).numpy()
    pix_to_face = np.full((B, H, W), -1, dtype=np.int64)
    zbuf = np.full((B, H, W), np.inf, dtype=np.float64)
    bary = np.empty((B, H, W, 3), dtype=np.float32 if points_pix.dtype == torch.float32 else np.float64)
    n_bands = max(1, min(H, math.ceil(2 * numba.get_num_threads() / max(B, 1))))
    if B and H and W:
        _zbuffer_kernel(pts, fcs, fr[:, 0].copy(), fr[:, 1].copy(), float(znear), n_bands, pix_to_face, zbuf, bary)
    return torch.from_numpy(pix_to_face), torch.from_numpy(bary), torch.from_numpy(zbuf)


def select_faces_numba(points_pix, faces, image_size, face_range=None, znear=1e-3):
    """CPU face selection only; returns (B, H, W) int64 on the device of ``points_pix``."""
    return rasterize_numba(points_pix, faces, image_size, face_range, znear)[0].to(points_pix.device)


def select_faces_torch(points_pix, faces, image_size, face_range=None, znear=1e-3, max_candidates=2**24):
    """Vectorised torch z-buffer over face bounding boxes (any device).

    Every (face, pixel-in-its-bounding-box) pair becomes one candidate; the z-buffer
    is two ``scatter_reduce('amin')`` passes (depth, then face index among the
    winners). Images are processed in groups so that at most ``max_candidates``
    candidates are alive at once.
    """
    H, W = image_size
    B, device = points_pix.shape[0], points_pix.device
    pix_to_face = torch.full((B, H, W), -1, dtype=torch.int64, device=device)
    if B == 0 or H == 0 or W == 0 or faces.shape[0] == 0:
        return pix_to_face
    fr = _face_range(face_range, B, faces.shape[0], device)
    pts = points_pix.detach().to(torch.float64)
    faces = faces.to(device)
    tri = pts[:, faces]  # (B, F, 3, 3)
    x, y, z = tri[..., 0], tri[..., 1], tri[..., 2]
    fidx = torch.arange(faces.shape[0], device=device)
    in_range = (fidx[None] >= fr[:, :1]) & (fidx[None] < fr[:, 1:])
    area = (x[..., 2] - x[..., 0]) * (y[..., 1] - y[..., 0]) - (y[..., 2] - y[..., 0]) * (x[..., 1] - x[..., 0])
    jmin = torch.ceil(x.min(-1).values - 0.5).clamp(0, W)
    jmax = torch.floor(x.max(-1).values - 0.5).clamp(-1, W - 1)
    imin = torch.ceil(y.min(-1).values - 0.5).clamp(0, H)
    imax = torch.floor(y.max(-1).values - 0.5).clamp(-1, H - 1)
    valid = in_range & (z.min(-1).values >= znear) & (area != 0) & torch.isfinite(area)
    nx = (jmax - jmin + 1).clamp(min=0)
    ny = (imax - imin + 1).clamp(min=0)
    count = torch.where(valid, nx * ny, torch.zeros_like(nx)).to(torch.int64)  # (B, F)

    # one device -> host transfer per call (not one per image): the group boundaries and
    # candidate totals are planned on the host
    per_image = count.sum(1).tolist()
    start = 0
    while start < B:
        # group consecutive images while the candidate count stays bounded
        stop, total = start + 1, per_image[start]
        while stop < B and total + per_image[stop] <= max_candidates:
            total += per_image[stop]
            stop += 1
        _zbuffer_group(slice(start, stop), total, tri, count, jmin, imin, nx, area, H, W, pix_to_face)
        start = stop
    return pix_to_face


def _zbuffer_group(group, total, tri, count, jmin, imin, nx, area, H, W, pix_to_face):
    device = tri.device
    cnt = count[group].reshape(-1)
    if total == 0:
        return
    n_faces = tri.shape[1]
    # output_size given: no device sync to size the result
    pair = torch.repeat_interleave(torch.arange(cnt.numel(), device=device), cnt, output_size=total)  # b_local * F + f
    first = torch.cumsum(cnt, 0) - cnt
    local = torch.arange(total, device=device) - first[pair]
    b_local = torch.div(pair, n_faces, rounding_mode="floor")
    f = pair - b_local * n_faces
    b = b_local + group.start
    width = nx[b, f].to(torch.int64)
    j = jmin[b, f].to(torch.int64) + local % width
    i = imin[b, f].to(torch.int64) + torch.div(local, width, rounding_mode="floor")
    t = tri[b, f]  # (N, 3, 3)
    px = j.to(t.dtype) + 0.5
    py = i.to(t.dtype) + 0.5
    x0, y0, z0 = t[:, 0, 0], t[:, 0, 1], t[:, 0, 2]
    x1, y1, z1 = t[:, 1, 0], t[:, 1, 1], t[:, 1, 2]
    x2, y2, z2 = t[:, 2, 0], t[:, 2, 1], t[:, 2, 2]
    inv_area = 1.0 / area[b, f]
    w0 = ((px - x1) * (y2 - y1) - (py - y1) * (x2 - x1)) * inv_area
    w1 = ((px - x2) * (y0 - y2) - (py - y2) * (x0 - x2)) * inv_area
    w2 = ((px - x0) * (y1 - y0) - (py - y0) * (x1 - x0)) * inv_area
    inside = (w0 >= 0) & (w1 >= 0) & (w2 >= 0)
    # masked with where (not boolean indexing) so that nothing waits for the device
    depth = torch.where(inside, 1.0 / (w0 / z0 + w1 / z1 + w2 / z2), math.inf)
    pix = (b * H + i) * W + j
    n_pix = pix_to_face.numel()
    zbuf = torch.full((n_pix,), math.inf, dtype=depth.dtype, device=device)
    zbuf.scatter_reduce_(0, pix, depth, reduce="amin")
    none = torch.iinfo(torch.int64).max
    winner = inside & (depth == zbuf[pix])
    best = torch.full((n_pix,), none, dtype=torch.int64, device=device)
    best.scatter_reduce_(0, pix, torch.where(winner, f, none), reduce="amin")
    flat = pix_to_face.view(-1)
    flat.copy_(torch.where(best != none, best, flat))
