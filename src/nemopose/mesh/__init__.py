"""Meshes: the container, file I/O, cuboids, decimation."""

from .types import Mesh

__all__ = ["Mesh"]
