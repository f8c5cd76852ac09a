"""Meshes: the container, file I/O, cuboids, decimation."""

from .cuboid import (
    CUBOID_MODES,
    CUBOID_RULES,
    cuboid_mesh,
    fit_box,
    fit_box_release,
    make_cuboids,
    multi_cuboid,
    release_cuboid_mesh,
    single_cuboid,
)
from .decimate import compact, decimate
from .io import (
    MeshFormatError,
    read_mesh,
    read_obj,
    read_off,
    read_pascal_cad_keypoints,
    read_pascal_cad_mat,
    write_obj,
    write_off,
)
from .types import Mesh

__all__ = [
    "Mesh",
    "MeshFormatError",
    "read_off",
    "write_off",
    "read_obj",
    "write_obj",
    "read_mesh",
    "read_pascal_cad_mat",
    "read_pascal_cad_keypoints",
    "fit_box",
    "cuboid_mesh",
    "single_cuboid",
    "multi_cuboid",
    "make_cuboids",
    "CUBOID_MODES",
    "CUBOID_RULES",
    "fit_box_release",
    "release_cuboid_mesh",
    "decimate",
    "compact",
]
