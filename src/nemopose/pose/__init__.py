"""Pose estimation by render-and-compare: the initial-pose grid, the clutter-robust
objective, and the batched optimiser.

    PoseSolver(meshes, vertex_banks, clutter, PoseConfig(...)).solve(features, principal, focal, viewport, subtype)
        -> PoseResult (azimuth, elevation, theta, distance, loss, init_index, subtype, occluder map, ...)

Modules: ``config`` (:class:`PoseConfig`), ``grid`` (the table of initial poses and start
distances), ``grid_scoring`` (scoring every initial pose, and the start shift),
``objective`` (the loss: its torch form, the dense oracle), ``kernels`` (its numba form),
``solver`` (the search: grid scoring, then Adam).

Only ``config`` (no torch import) is imported eagerly, so that the command line's
``--help`` does not import torch; the other names load on first access.
"""

from .config import PoseConfig, SolverInputError

__all__ = [
    "CLASS_DISTANCES",
    "DEFAULT_DISTANCE",
    "INIT_GRIDS",
    "class_distance",
    "init_poses",
    "ImageScores",
    "MeshSet",
    "covered_sum",
    "dense_loss",
    "image_scores",
    "loss_from_sum",
    "refine_fused",
    "score_maps",
    "PoseConfig",
    "PoseResult",
    "PoseSolver",
    "SolverInputError",
    "adam_update",
    "pose_from_camera_position",
]

# the other names, by the module that holds them (imported on first access)
_LAZY_MODULES = {
    "grid": ("CLASS_DISTANCES", "DEFAULT_DISTANCE", "INIT_GRIDS", "class_distance", "init_poses"),
    "objective": (
        "ImageScores",
        "MeshSet",
        "covered_sum",
        "dense_loss",
        "image_scores",
        "loss_from_sum",
        "refine_fused",
        "score_maps",
    ),
    "solver": ("PoseResult", "PoseSolver", "adam_update", "pose_from_camera_position"),
}
_MODULE_OF = {name: module for module, names in _LAZY_MODULES.items() for name in names}


def __getattr__(name):
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(f".{module}", __name__), name)


def __dir__():
    return sorted(set(globals()) | set(__all__))  # the lazy names too, for help() and tab completion
