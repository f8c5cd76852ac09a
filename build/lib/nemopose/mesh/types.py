"""The mesh container shared by every part of nemopose."""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["Mesh"]


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh in its own (CAD) frame.

    Attributes:
        vertices: (V, 3) float tensor, CAD units, Z up.
        faces: (F, 3) int64 tensor; ``faces[f, k]`` is the 0-based index of the k-th
            corner of face ``f``.
    """

    vertices: torch.Tensor
    faces: torch.Tensor

    def __post_init__(self):
        v = torch.as_tensor(self.vertices)
        if not v.is_floating_point():
            v = v.to(torch.get_default_dtype())
        f = torch.as_tensor(self.faces, dtype=torch.int64, device=v.device)
        if v.dim() != 2 or v.shape[1] != 3:
            raise ValueError(f"expected vertices of shape (V, 3); got {tuple(v.shape)}")
        if f.dim() != 2 or f.shape[1] != 3:
            if f.numel() == 0:
                f = f.reshape(0, 3)
            else:
                raise ValueError(f"expected faces of shape (F, 3); got {tuple(f.shape)}")
        if f.numel() and (int(f.min()) < 0 or int(f.max()) >= v.shape[0]):
            raise ValueError(f"face indices must lie in [0, {v.shape[0]}); got [{int(f.min())}, {int(f.max())}]")
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)

    @property
    def num_vertices(self) -> int:
        return self.vertices.shape[0]

    @property
    def num_faces(self) -> int:
        return self.faces.shape[0]

    def to(self, *args, **kwargs) -> "Mesh":
        """Move vertices (device/dtype) and faces (device only)."""
        v = self.vertices.to(*args, **kwargs)
        return Mesh(v, self.faces.to(v.device))

    def bounds(self) -> torch.Tensor:
        """(2, 3): per-axis minimum and maximum of the vertices."""
        return torch.stack([self.vertices.min(0).values, self.vertices.max(0).values])
