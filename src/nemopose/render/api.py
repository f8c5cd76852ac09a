"""Public rendering entry points."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch

from ..geometry import PascalCamera
from .fragments import Fragments, fragments_from_kernel, fragments_from_pix_to_face, interpolate_channels_first
from .kernels import rasterize_numba, select_faces_torch

__all__ = [
    "rasterize",
    "rasterize_mesh",
    "render_features",
    "vertex_visibility",
    "PackedMeshes",
    "pack_meshes",
]

BACKENDS = ("auto", "numba", "torch")


def _check_inputs(points_pix, faces, image_size, face_range):
    if points_pix.dim() != 3 or points_pix.shape[-1] != 3:
        raise ValueError(f"expected points_pix of shape (B, V, 3); got {tuple(points_pix.shape)}")
    if faces.dim() != 2 or faces.shape[-1] != 3:
        raise ValueError(f"expected faces of shape (F, 3); got {tuple(faces.shape)}")
    if faces.dtype != torch.int64:
        raise ValueError(f"expected faces of dtype int64; got {faces.dtype}")
    if len(image_size) != 2 or min(image_size) < 0:
        raise ValueError(f"expected image_size (H, W); got {image_size!r}")
    if face_range is not None and tuple(face_range.shape) != (points_pix.shape[0], 2):
        raise ValueError(f"expected face_range of shape ({points_pix.shape[0]}, 2); got {tuple(face_range.shape)}")


def rasterize(
    points_pix: torch.Tensor,
    faces: torch.Tensor,
    image_size: tuple[int, int],
    *,
    face_range: torch.Tensor | None = None,
    znear: float = 1e-3,
    backend: str = "auto",
) -> Fragments:
    """Hard z-buffer rasterization of screen-space triangles.

    Args:
        points_pix: (B, V, 3) vertices as ``(x_pix, y_pix, depth)``, as returned by
            :meth:`PascalCamera.to_pixels`.
        faces: (F, 3) int64 vertex indices.
        image_size: (H, W).
        face_range: optional (B, 2) int64 ``[start, end)``: image ``b`` only draws faces
            ``start..end-1`` (several meshes packed into one, see :func:`pack_meshes`).
        znear: faces with any corner at a smaller depth are culled whole.
        backend: "numba" (CPU kernel), "torch" (vectorised, any device) or "auto"
            (numba for CPU tensors, torch otherwise).
    Returns:
        :class:`Fragments`; ``pix_to_face`` has no gradient, ``bary`` and ``depth`` are
        differentiable with respect to ``points_pix``.
    """
    _check_inputs(points_pix, faces, image_size, face_range)
    image_size = (int(image_size[0]), int(image_size[1]))
    if backend == "auto":
        backend = "numba" if points_pix.device.type == "cpu" else "torch"
    if backend == "numba":
        if points_pix.device.type != "cpu":
            raise ValueError("the numba rasterizer backend needs CPU tensors; use backend='torch' on other devices")
        pix_to_face, bary, depth = rasterize_numba(points_pix, faces, image_size, face_range, znear)
        return fragments_from_kernel(points_pix, faces, pix_to_face, bary, depth)
    if backend == "torch":
        pix_to_face = select_faces_torch(points_pix, faces, image_size, face_range, znear)
        return fragments_from_pix_to_face(pix_to_face, points_pix, faces.to(points_pix.device))
    raise ValueError(f"unknown backend {backend!r}; expected one of {BACKENDS}")


@dataclass(frozen=True)
class PackedMeshes:
    """Several meshes concatenated into one vertex and face table.

    Attributes:
        vertices: (sum V_m, 3); faces: (sum F_m, 3) indices into the packed vertices;
        vertex_offsets, face_offsets: (M + 1,) int64, mesh ``m`` owns rows
        ``offsets[m]:offsets[m + 1]``.
    """

    vertices: torch.Tensor
    faces: torch.Tensor
    vertex_offsets: torch.Tensor
    face_offsets: torch.Tensor

    @property
    def num_meshes(self) -> int:
        return self.vertex_offsets.shape[0] - 1

    def face_range(self, mesh_index: torch.Tensor) -> torch.Tensor:
        """(B, 2) face ranges for a (B,) tensor of mesh indices."""
        mesh_index = mesh_index.to(self.face_offsets.device)
        return torch.stack([self.face_offsets[mesh_index], self.face_offsets[mesh_index + 1]], dim=-1)

    def pack_attributes(self, attributes: Sequence[torch.Tensor]) -> torch.Tensor:
        """Concatenate per-mesh (V_m, D) attributes in packed order."""
        for m, a in enumerate(attributes):
            n = int(self.vertex_offsets[m + 1] - self.vertex_offsets[m])
            if a.shape[0] != n:
                raise ValueError(f"attributes of mesh {m}: expected {n} rows; got {a.shape[0]}")
        return torch.cat(list(attributes), dim=0)


def pack_meshes(meshes) -> PackedMeshes:
    """Pack a sequence of :class:`nemopose.mesh.Mesh` (or (vertices, faces) pairs)."""
    verts, faces, v_off, f_off = [], [], [0], [0]
    for m in meshes:
        v, f = (m.vertices, m.faces) if hasattr(m, "vertices") else m
        faces.append(f + v_off[-1])
        verts.append(v)
        v_off.append(v_off[-1] + v.shape[0])
        f_off.append(f_off[-1] + f.shape[0])
    return PackedMeshes(
        torch.cat(verts),
        torch.cat(faces),
        torch.tensor(v_off, dtype=torch.int64, device=verts[0].device),
        torch.tensor(f_off, dtype=torch.int64, device=verts[0].device),
    )


def rasterize_mesh(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    camera: PascalCamera,
    image_size: tuple[int, int],
    *,
    face_range: torch.Tensor | None = None,
    znear: float = 1e-3,
    backend: str = "auto",
) -> Fragments:
    """Project CAD-frame vertices (V, 3) or (B, V, 3) with ``camera`` and rasterize."""
    points_pix = camera.to_pixels(vertices)
    if points_pix.shape[0] == 1 and camera.batch_size > 1:
        points_pix = points_pix.expand(camera.batch_size, -1, -1)
    return rasterize(points_pix, faces, image_size, face_range=face_range, znear=znear, backend=backend)


def render_features(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    vertex_features: torch.Tensor,
    camera: PascalCamera,
    image_size: tuple[int, int],
    *,
    face_range: torch.Tensor | None = None,
    znear: float = 1e-3,
    backend: str = "auto",
):
    """Render per-vertex features at B camera poses.

    Args:
        vertices: (V, 3) CAD-frame vertices (or a packed table, with ``face_range``).
        faces: (F, 3) int64.
        vertex_features: (V, D) or (B, V, D).
        camera: :class:`PascalCamera` with B poses, in the pixel frame of the output
            (use ``camera.scaled(1/8)`` for a stride-8 feature map).
        image_size: (H, W) of the output.
    Returns:
        features: (B, D, H, W), barycentric interpolation of the features of the closest
            face, zero where no face covers the pixel (contiguous on CPU);
        mask: (B, H, W) bool coverage.
    """
    fragments = rasterize_mesh(vertices, faces, camera, image_size, face_range=face_range, znear=znear, backend=backend)
    interp_backend = "auto" if backend == "auto" else ("numba" if backend == "numba" else "torch")
    features = interpolate_channels_first(fragments, faces.to(vertices.device), vertex_features, backend=interp_backend)
    return features, fragments.mask


def vertex_visibility(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    camera: PascalCamera,
    image_size: tuple[int, int],
    *,
    rel_tol: float = 1e-2,
    znear: float = 1e-3,
) -> torch.Tensor:
    """Which vertices are seen at each pose, from the z-buffer.

    A vertex is visible when it projects inside the image, lies in front of the camera,
    and at one of the four pixel centres around its projection the drawn face is one
    of its own faces or the z-buffer depth is at least its depth (within ``rel_tol``,
    relative). Looking at four centres keeps vertices that sit exactly on the
    silhouette, where the nearest centre may fall just outside the object.

    Args:
        vertices: (V, 3) CAD frame (or (B, V, 3)); faces: (F, 3).
        camera: B poses, in the pixel frame of ``image_size``.
    Returns:
        (B, V) bool.
    """
    H, W = image_size
    points_pix = camera.to_pixels(vertices)
    if points_pix.shape[0] == 1 and camera.batch_size > 1:
        points_pix = points_pix.expand(camera.batch_size, -1, -1)
    with torch.no_grad():
        points_pix = points_pix.detach()
        fragments = rasterize(points_pix, faces, image_size, znear=znear)
        B, V = points_pix.shape[:2]
        device = points_pix.device
        x, y, depth = points_pix.unbind(-1)
        inside = (x >= 0) & (x < W) & (y >= 0) & (y < H) & (depth >= znear)
        b = torch.arange(B, device=device)[:, None].expand(B, V)
        vid = torch.arange(V, device=device)[None, :, None]
        faces = faces.to(device)
        j0 = torch.floor(x - 0.5).long()
        i0 = torch.floor(y - 0.5).long()
        seen = torch.zeros(B, V, dtype=torch.bool, device=device)
        for di in (0, 1):
            for dj in (0, 1):
                i, j = i0 + di, j0 + dj
                valid = (i >= 0) & (i < H) & (j >= 0) & (j < W)
                ic, jc = i.clamp(0, H - 1), j.clamp(0, W - 1)
                face_there = fragments.pix_to_face[b, ic, jc]
                hit = valid & (face_there >= 0)
                own = (faces[face_there.clamp(min=0)] == vid).any(-1)
                not_behind = depth <= fragments.depth[b, ic, jc] * (1 + rel_tol)
                seen |= hit & (own | not_behind)
        return inside & seen
