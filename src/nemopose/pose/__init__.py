"""Pose estimation by render-and-compare: the initial-pose grid, the clutter-robust
objective, and the batched optimiser.

    PoseSolver(meshes, vertex_banks, clutter, PoseConfig(...)).solve(features, principal, focal, viewport, subtype)
        -> PoseResult (azimuth, elevation, theta, distance, loss, init_index, subtype, occluder map, ...)

Modules: ``grid`` (the table of initial poses and start distances), ``grid_scoring``
(scoring every initial pose, and the start shift), ``objective`` (the loss: its torch
form, the dense oracle), ``kernels`` (its numba form), ``solver`` (the search: grid
scoring, then Adam).
"""

from .grid import CLASS_DISTANCES, DEFAULT_DISTANCE, INIT_GRIDS, class_distance, init_poses
from .objective import ImageScores, MeshSet, covered_sum, dense_loss, image_scores, loss_from_sum, refine_fused, score_maps
from .solver import PoseConfig, PoseResult, PoseSolver, SolverInputError, adam_update, pose_from_camera_position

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
