"""Pose estimation by render-and-compare: the initial-pose grid, the clutter-robust
objective, and the batched optimiser.

    PoseSolver(meshes, vertex_banks, clutter, PoseConfig(...)).solve(features, principal, focal, viewport, subtype)
        -> PoseResult (azimuth, elevation, theta, distance, loss, init_index, subtype, occluder map, ...)

Only ``config`` (:class:`PoseConfig`, no torch import) is imported eagerly, so that the
command line's ``--help`` does not import torch; the other names load on first access.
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

_LAZY = {
    "CLASS_DISTANCES": "grid",
    "DEFAULT_DISTANCE": "grid",
    "INIT_GRIDS": "grid",
    "class_distance": "grid",
    "init_poses": "grid",
    "ImageScores": "objective",
    "MeshSet": "objective",
    "covered_sum": "objective",
    "dense_loss": "objective",
    "image_scores": "objective",
    "loss_from_sum": "objective",
    "refine_fused": "objective",
    "score_maps": "objective",
    "PoseResult": "solver",
    "PoseSolver": "solver",
    "adam_update": "solver",
    "pose_from_camera_position": "solver",
}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))  # the lazy names too, for help() and tab completion
