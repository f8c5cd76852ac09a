"""Differentiable feature rasterizer (hard z-buffer, one face per pixel).

``rasterize`` picks the closest face per pixel and computes perspective-correct
barycentrics and depth, with compiled CPU kernels (numba, hand-written backward) or
vectorised torch (any device, used on CUDA; autograd); gradients reach vertex positions
and camera poses, the face selection itself is discrete. ``interpolate`` /
``interpolate_channels_first`` turn per-vertex attributes into pixel maps.
``reference.rasterize_reference`` is the slow oracle the tests compare against.
"""

from .api import PackedMeshes, pack_meshes, rasterize, rasterize_mesh, render_features, vertex_visibility
from .fragments import Fragments, interpolate, interpolate_channels_first
from .reference import rasterize_reference

__all__ = [
    "Fragments",
    "PackedMeshes",
    "interpolate",
    "interpolate_channels_first",
    "pack_meshes",
    "rasterize",
    "rasterize_mesh",
    "rasterize_reference",
    "render_features",
    "vertex_visibility",
]
