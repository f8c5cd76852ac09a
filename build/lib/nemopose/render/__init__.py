"""Differentiable feature rasterizer (hard z-buffer, one face per pixel).

``rasterize`` picks the closest face per pixel with a compiled CPU kernel (numba) or a
vectorised torch kernel (any device, used on CUDA), then computes perspective-correct
barycentrics and depth in torch so gradients reach vertex positions and camera poses.
``reference.rasterize_reference`` is the slow oracle the tests compare against.
"""

from .api import PackedMeshes, pack_meshes, rasterize, rasterize_mesh, render_features, vertex_visibility
from .fragments import Fragments, interpolate
from .reference import rasterize_reference

__all__ = [
    "Fragments",
    "PackedMeshes",
    "interpolate",
    "pack_meshes",
    "rasterize",
    "rasterize_mesh",
    "rasterize_reference",
    "render_features",
    "vertex_visibility",
]
