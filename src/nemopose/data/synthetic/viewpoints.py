"""The viewpoint distribution of the synthetic benchmark (PASCAL3D+-like).

PASCAL3D+ viewpoints cover every azimuth, mostly low elevations (photos are taken from
about the object's height, rarely from below, sometimes from above) and small in-plane
rotations. Angles are radians; the defaults are given in degrees for readability.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Viewpoint", "ViewpointDistribution", "sample_viewpoint"]


@dataclass(frozen=True)
class Viewpoint:
    """One PASCAL3D+ viewpoint (radians, CAD units)."""

    azimuth: float
    elevation: float
    theta: float
    distance: float


@dataclass(frozen=True)
class ViewpointDistribution:
    """Mixture model of viewpoints (all angles in degrees here, radians out).

    Attributes:
        low_weight, low_mean, low_sd: the main mode, near-eye-level views.
        high_weight, high_range: views from above, uniform in ``high_range``.
        below_mean, below_sd: the rest: slightly from below.
        elevation_range: elevations are clipped to this range.
        theta_sd, theta_max: in-plane rotation, normal and clipped.
        distance_jitter: the distance is the class distance times a log-uniform factor
            in this range.
    """

    low_weight: float = 0.7
    low_mean: float = 8.0
    low_sd: float = 7.0
    high_weight: float = 0.2
    high_range: tuple[float, float] = (20.0, 55.0)
    below_mean: float = -5.0
    below_sd: float = 4.0
    elevation_range: tuple[float, float] = (-20.0, 60.0)
    theta_sd: float = 5.0
    theta_max: float = 15.0
    distance_jitter: tuple[float, float] = (0.8, 1.25)

    def __post_init__(self):
        if not (0 <= self.low_weight and 0 <= self.high_weight and self.low_weight + self.high_weight <= 1):
            raise ValueError(
                f"mixture weights must be in [0, 1] and sum to at most 1; got {self.low_weight}, {self.high_weight}"
            )
        if not 0 < self.distance_jitter[0] <= self.distance_jitter[1]:
            raise ValueError(f"distance_jitter must be 0 < lo <= hi; got {self.distance_jitter}")


def sample_viewpoint(
    rng: np.random.Generator, distance: float, dist: ViewpointDistribution = ViewpointDistribution()
) -> Viewpoint:
    """Draw one viewpoint; ``distance`` is the class's typical camera distance."""
    azimuth = rng.uniform(0.0, 2 * math.pi)
    u = rng.random()
    if u < dist.low_weight:
        elevation = rng.normal(dist.low_mean, dist.low_sd)
    elif u < dist.low_weight + dist.high_weight:
        elevation = rng.uniform(*dist.high_range)
    else:
        elevation = rng.normal(dist.below_mean, dist.below_sd)
    elevation = float(np.clip(elevation, *dist.elevation_range))
    theta = float(np.clip(rng.normal(0.0, dist.theta_sd), -dist.theta_max, dist.theta_max))
    lo, hi = dist.distance_jitter
    jitter = math.exp(rng.uniform(math.log(lo), math.log(hi)))
    return Viewpoint(
        azimuth=float(azimuth) % (2 * math.pi),
        elevation=math.radians(elevation),
        theta=math.radians(theta),
        distance=float(distance) * jitter,
    )
