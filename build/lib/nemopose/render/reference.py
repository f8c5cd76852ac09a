"""The slow, obviously-correct rasterizer: the test oracle for the fast paths.

It tests every pixel centre against every face (dense, O(B H W F)), solves for the
barycentric coordinates with Cramer's rule (not the edge functions the fast path
uses), keeps the nearest face, and computes barycentrics and depth with autograd.
Same signature and output as :func:`nemopose.render.rasterize`. Only for small inputs.
"""

from __future__ import annotations

import torch

from .fragments import Fragments

__all__ = ["rasterize_reference"]


def rasterize_reference(points_pix, faces, image_size, face_range=None, znear=1e-3) -> Fragments:
    H, W = image_size
    B = points_pix.shape[0]
    dtype, device = points_pix.dtype, points_pix.device
    ys, xs = torch.meshgrid(
        torch.arange(H, dtype=dtype, device=device) + 0.5,
        torch.arange(W, dtype=dtype, device=device) + 0.5,
        indexing="ij",
    )
    px, py = xs.reshape(-1, 1), ys.reshape(-1, 1)  # (HW, 1) against (1, F)
    p2f_all, bary_all, depth_all = [], [], []
    for b in range(B):
        lo, hi = (0, faces.shape[0]) if face_range is None else (int(face_range[b, 0]), int(face_range[b, 1]))
        face_ids = torch.arange(lo, hi, device=device)
        if hi <= lo:
            p2f_all.append(torch.full((H, W), -1, dtype=torch.int64, device=device))
            bary_all.append(torch.zeros(H, W, 3, dtype=dtype, device=device) * points_pix[b].sum())
            depth_all.append(torch.zeros(H, W, dtype=dtype, device=device) * points_pix[b].sum())
            continue
        tri = points_pix[b][faces[lo:hi]]  # (F, 3, 3)
        x0, y0, z0 = tri[:, 0, 0], tri[:, 0, 1], tri[:, 0, 2]
        x1, y1, z1 = tri[:, 1, 0], tri[:, 1, 1], tri[:, 1, 2]
        x2, y2, z2 = tri[:, 2, 0], tri[:, 2, 1], tri[:, 2, 2]
        # p - v0 = l1 (v1 - v0) + l2 (v2 - v0)
        a, c = x1 - x0, x2 - x0
        bb, d = y1 - y0, y2 - y0
        det = a * d - c * bb
        ok = (det != 0) & (z0 >= znear) & (z1 >= znear) & (z2 >= znear)
        det_safe = torch.where(ok, det, torch.ones_like(det))
        rx, ry = px - x0, py - y0
        l1 = (rx * d - c * ry) / det_safe
        l2 = (a * ry - rx * bb) / det_safe
        l0 = 1.0 - l1 - l2
        inside = ok & (l0 >= 0) & (l1 >= 0) & (l2 >= 0)  # (HW, F)
        inv_z = l0 / z0 + l1 / z1 + l2 / z2
        depth = 1.0 / torch.where(inside, inv_z, torch.ones_like(inv_z))
        masked = torch.where(inside, depth.detach(), torch.full_like(depth, float("inf")))
        best_depth, best = masked.min(dim=1)  # first minimum = lowest face index on ties
        covered = torch.isfinite(best_depth)
        rows = torch.arange(H * W, device=device)
        sel = lambda t: t[rows, best]  # noqa: E731
        w = torch.stack([sel(l0) / z0[best], sel(l1) / z1[best], sel(l2) / z2[best]], dim=-1)
        dep = sel(depth)
        bary = w * dep[:, None]
        zero = torch.zeros((), dtype=dtype, device=device)
        p2f_all.append(torch.where(covered, face_ids[best], torch.full_like(best, -1)).reshape(H, W))
        bary_all.append(torch.where(covered[:, None], bary, zero).reshape(H, W, 3))
        depth_all.append(torch.where(covered, dep, zero).reshape(H, W))
    if B == 0:
        return Fragments(
            torch.empty(0, H, W, dtype=torch.int64, device=device),
            torch.empty(0, H, W, 3, dtype=dtype, device=device),
            torch.empty(0, H, W, dtype=dtype, device=device),
        )
    return Fragments(torch.stack(p2f_all), torch.stack(bary_all), torch.stack(depth_all))
