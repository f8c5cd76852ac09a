"""Mesh decimation (quadric edge collapse, via the ``fast_simplification`` package)."""

from __future__ import annotations

import numpy as np
import torch

from .types import Mesh

__all__ = ["decimate", "compact"]


def compact(mesh: Mesh) -> Mesh:
    """Drop degenerate triangles (a repeated corner) and vertices no triangle references.

    Surviving vertices keep their relative order; faces are re-indexed accordingly.
    """
    f = mesh.faces
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f = f[keep]
    used = torch.zeros(mesh.num_vertices, dtype=torch.bool, device=f.device)
    used[f.reshape(-1)] = True
    new_index = torch.cumsum(used.to(torch.int64), 0) - 1  # (V,): new index of each kept vertex
    return Mesh(mesh.vertices[used], new_index[f])


def decimate(mesh: Mesh, target_vertices: int, *, max_rounds: int = 3) -> Mesh:
    """Simplify ``mesh`` to about ``target_vertices`` vertices.

    Degenerate triangles and unreferenced vertices are removed first (CAD files often
    carry some); a mesh that then has at most ``target_vertices`` vertices is returned as
    is (the input itself when nothing was removed). Otherwise the face reduction asked of
    ``fast_simplification`` is ``1 - target / V`` (a closed triangle mesh has about twice
    as many faces as vertices, so both shrink alike); when the vertex count misses the
    target by more than 5 %, the face target is rescaled and the collapse rerun from the
    original (at most ``max_rounds`` runs).

    Args:
        mesh: triangle mesh, vertices (V, 3), faces (F, 3).
        target_vertices: wanted vertex count (>= 4).
    Returns:
        Mesh with unreferenced vertices removed; same dtype and device as the input.
    """
    import fast_simplification

    if int(target_vertices) < 4:
        raise ValueError(f"expected target_vertices >= 4; got {target_vertices}")
    target_vertices = int(target_vertices)
    clean = compact(mesh)
    if clean.num_vertices <= target_vertices:
        return mesh if clean.num_vertices == mesh.num_vertices and clean.num_faces == mesh.num_faces else clean

    points = clean.vertices.detach().cpu().to(torch.float64).numpy()
    triangles = clean.faces.cpu().numpy().astype(np.int32)
    target_faces = clean.num_faces * target_vertices / clean.num_vertices
    best = None
    for _ in range(max_rounds):
        reduction = float(np.clip(1.0 - target_faces / clean.num_faces, 0.0, 0.999))
        out_points, out_faces = fast_simplification.simplify(points, triangles, target_reduction=reduction)
        result = compact(Mesh(torch.from_numpy(np.asarray(out_points)), torch.from_numpy(np.asarray(out_faces))))
        miss = abs(result.num_vertices - target_vertices) / target_vertices
        if best is None or miss < best[0]:
            best = (miss, result)
        if miss <= 0.05 or result.num_vertices == 0:
            break
        target_faces *= target_vertices / max(result.num_vertices, 1)
    result = best[1]
    device = mesh.vertices.device
    return Mesh(result.vertices.to(dtype=mesh.vertices.dtype, device=device), result.faces.to(device))
