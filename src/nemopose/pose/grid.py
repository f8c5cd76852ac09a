"""The initial-pose grids and per-class start distances of the render-and-compare search.

NeMo scores a fixed grid of poses, keeps the best one and refines only that one. The
standard grid (the NeMo release's) has 144 poses: azimuth 0..330 degrees
in steps of 30 (12), elevation -30, 0, 30, 60 degrees (4), theta -30, 0, 30 degrees (3).
The paper's sensitivity study (its Table 5) also uses 72, 36, 12, 6 and 1 "uniformly
sampled" poses without saying which; the smaller grids here keep the full azimuth ring
as long as possible, because azimuth is the angle the loss is least sure about:

=====  ===========================  ====================  ================
poses  azimuth (deg)                elevation (deg)       theta (deg)
=====  ===========================  ====================  ================
144    0, 30, ..., 330 (12)         -30, 0, 30, 60        -30, 0, 30
72     0, 30, ..., 330 (12)         0, 30                 -30, 0, 30
36     0, 30, ..., 330 (12)         0                     -30, 0, 30
12     0, 30, ..., 330 (12)         0                     0
6      0, 60, ..., 300 (6)          0                     0
1      0                            0                     0
=====  ===========================  ====================  ================

Poses are ordered azimuth-major, then elevation, then theta (row ``i`` of 144 is
azimuth ``i // 12``, elevation ``(i // 3) % 4``, theta ``i % 3``).
"""

from __future__ import annotations

import math

import torch

__all__ = ["INIT_GRIDS", "CLASS_DISTANCES", "DEFAULT_DISTANCE", "init_poses", "class_distance"]

#: number of poses -> (azimuths, elevations, thetas) in degrees.
INIT_GRIDS: dict[int, tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]] = {
    144: (tuple(range(0, 360, 30)), (-30.0, 0.0, 30.0, 60.0), (-30.0, 0.0, 30.0)),
    72: (tuple(range(0, 360, 30)), (0.0, 30.0), (-30.0, 0.0, 30.0)),
    36: (tuple(range(0, 360, 30)), (0.0,), (-30.0, 0.0, 30.0)),
    12: (tuple(range(0, 360, 30)), (0.0,), (0.0,)),
    6: (tuple(range(0, 360, 60)), (0.0,), (0.0,)),
    1: ((0.0,), (0.0,), (0.0,)),
}

#: Start distance per PASCAL3D+ class, in the scale-normalised crop (focal 1), from the
#: published release.
CLASS_DISTANCES: dict[str, float] = {
    "aeroplane": 7.0,
    "bicycle": 5.2,
    "boat": 8.0,
    "bottle": 5.75,
    "bus": 5.2,
    "car": 5.0,
    "chair": 4.0,
    "diningtable": 7.0,
    "motorbike": 4.5,
    "sofa": 5.4,
    "train": 3.75,
    "tvmonitor": 5.5,
}
#: Start distance for categories without an entry: the crop rule shows every object as
#: it would appear at distance 5.
DEFAULT_DISTANCE = 5.0


def class_distance(category: str | None) -> float:
    """The start distance of a category (``DEFAULT_DISTANCE`` when it has no entry)."""
    return CLASS_DISTANCES.get(category or "", DEFAULT_DISTANCE)


def init_poses(num_poses: int = 144, dtype=torch.float64) -> torch.Tensor:
    """The initial-pose grid with ``num_poses`` poses (a key of :data:`INIT_GRIDS`).

    Returns:
        (N, 3) ``(azimuth, elevation, theta)`` in radians, ordered azimuth-major.
    """
    if num_poses not in INIT_GRIDS:
        raise ValueError(f"unknown initial-pose grid size {num_poses}; expected one of {sorted(INIT_GRIDS)}")
    azimuths, elevations, thetas = INIT_GRIDS[num_poses]
    grid = torch.tensor([[a, e, t] for a in azimuths for e in elevations for t in thetas], dtype=torch.float64) * (
        math.pi / 180.0
    )
    return grid.to(dtype)
