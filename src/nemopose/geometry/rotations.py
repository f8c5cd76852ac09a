"""Rotations in the PASCAL3D+ convention.

All functions are batched over arbitrary leading dimensions, work for float32 and
float64 on any device, and are differentiable. Angles are radians.

The PASCAL3D+ rotation (see ``docs/conventions.md``) is::

    R_cam_obj = Rz(theta) @ Rx(elevation - pi/2) @ Rz(-azimuth)

It maps CAD (object) coordinates, Z up, into the OpenGL-like camera frame (x right,
y up, looking down -z). It is also the rotation the evaluation compares
(StarMap's ``angle2dcm([a, e, theta])``).
"""

from __future__ import annotations

import math

import torch

__all__ = [
    "rot_x",
    "rot_z",
    "pose_to_rotation",
    "rotation_to_pose",
    "rotation_error",
    "wrap_angle",
]


def _as_tensor(x, like: torch.Tensor | None = None) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x
    if like is not None:
        return torch.as_tensor(x, dtype=like.dtype, device=like.device)
    return torch.as_tensor(x, dtype=torch.get_default_dtype())


def rot_z(angle: torch.Tensor) -> torch.Tensor:
    """Right-handed rotation about +Z: ``[[c, -s, 0], [s, c, 0], [0, 0, 1]]``.

    Args:
        angle: (...) radians.
    Returns:
        (..., 3, 3)
    """
    angle = _as_tensor(angle)
    c, s = torch.cos(angle), torch.sin(angle)
    zero, one = torch.zeros_like(angle), torch.ones_like(angle)
    rows = [
        torch.stack([c, -s, zero], dim=-1),
        torch.stack([s, c, zero], dim=-1),
        torch.stack([zero, zero, one], dim=-1),
    ]
    return torch.stack(rows, dim=-2)


def rot_x(angle: torch.Tensor) -> torch.Tensor:
    """Right-handed rotation about +X: ``[[1, 0, 0], [0, c, -s], [0, s, c]]``.

    Args:
        angle: (...) radians.
    Returns:
        (..., 3, 3)
    """
    angle = _as_tensor(angle)
    c, s = torch.cos(angle), torch.sin(angle)
    zero, one = torch.zeros_like(angle), torch.ones_like(angle)
    rows = [
        torch.stack([one, zero, zero], dim=-1),
        torch.stack([zero, c, -s], dim=-1),
        torch.stack([zero, s, c], dim=-1),
    ]
    return torch.stack(rows, dim=-2)


def pose_to_rotation(azimuth, elevation, theta) -> torch.Tensor:
    """The PASCAL3D+ rotation ``Rz(theta) @ Rx(elevation - pi/2) @ Rz(-azimuth)``.

    Args:
        azimuth, elevation, theta: broadcastable (...) tensors (or floats), radians.
    Returns:
        R_cam_obj: (..., 3, 3), object (CAD) frame -> camera frame.

    Example:
        >>> R = pose_to_rotation(torch.tensor(0.0), torch.tensor(0.0), torch.tensor(0.0))
        >>> R @ torch.tensor([0.0, 0.0, 1.0])   # CAD up is camera up
        tensor([0., 1., 0.])
    """
    azimuth = _as_tensor(azimuth)
    elevation = _as_tensor(elevation, azimuth)
    theta = _as_tensor(theta, azimuth)
    azimuth, elevation, theta = torch.broadcast_tensors(azimuth, elevation, theta)
    return rot_z(theta) @ rot_x(elevation - math.pi / 2) @ rot_z(-azimuth)


def _safe_atan2(y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """atan2 whose gradient is 0 instead of NaN at (0, 0)."""
    degenerate = (x == 0) & (y == 0)
    x_safe = torch.where(degenerate, torch.ones_like(x), x)
    return torch.where(degenerate, torch.zeros_like(x), torch.atan2(y, x_safe))


def rotation_to_pose(R: torch.Tensor, gimbal_eps: float | None = None):
    """Inverse of :func:`pose_to_rotation`.

    Args:
        R: (..., 3, 3) rotation matrices.
        gimbal_eps: below this value of ``cos(elevation)`` the pose is treated as gimbal
            locked; defaults to 1e-6 (float32: 1e-4).
    Returns:
        (azimuth, elevation, theta), each (...): azimuth in [0, 2 pi), elevation in
        [-pi/2, pi/2], theta in (-pi, pi].

    At elevation = +-90 degrees only ``theta - azimuth`` (top) or ``theta + azimuth``
    (bottom) is defined; we then return ``theta = 0`` and put the whole in-plane turn
    into the azimuth. No NaN is produced.
    """
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"expected R of shape (..., 3, 3); got {tuple(R.shape)}")
    if gimbal_eps is None:
        gimbal_eps = 1e-6 if R.dtype == torch.float64 else 1e-4
    # R = Rz(t) Rx(b) Rz(g) with b = e - pi/2, g = -a:
    #   R[2,:] = (sin b sin g, sin b cos g, cos b),  R[:,2] = (sin t sin b, -cos t sin b, cos b)
    #   and sin b = -cos e <= 0, cos b = sin e.
    r20, r21, r22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    r02, r12 = R[..., 0, 2], R[..., 1, 2]
    cos_e = torch.sqrt(torch.clamp(r20 * r20 + r21 * r21, min=0.0))
    cos_e_from_col = torch.sqrt(torch.clamp(r02 * r02 + r12 * r12, min=0.0))
    cos_e = 0.5 * (cos_e + cos_e_from_col)
    elevation = _safe_atan2(r22, cos_e)
    locked = cos_e < gimbal_eps

    azimuth_regular = _safe_atan2(r20, -r21)
    theta_regular = _safe_atan2(-r02, r12)
    # Gimbal lock: top view R = Rz(t - a); bottom view R = diag(1,-1,-1) Rz(-a) with t = 0.
    top = r22 > 0
    azimuth_top = _safe_atan2(-R[..., 1, 0], R[..., 0, 0])
    azimuth_bottom = _safe_atan2(R[..., 0, 1], R[..., 0, 0])
    azimuth_locked = torch.where(top, azimuth_top, azimuth_bottom)

    azimuth = torch.where(locked, azimuth_locked, azimuth_regular)
    theta = torch.where(locked, torch.zeros_like(theta_regular), theta_regular)
    elevation = torch.where(
        locked,
        torch.where(top, torch.full_like(elevation, math.pi / 2), torch.full_like(elevation, -math.pi / 2)),
        elevation,
    )
    return wrap_angle(azimuth), elevation, theta


WRAPS = ("0,2pi", "-pi,pi")


def wrap_angle(angle: torch.Tensor, wrap: str = "0,2pi") -> torch.Tensor:
    """Angles (any shape, radians) wrapped into ``[0, 2 pi)`` (``'0,2pi'``, the azimuth
    range) or ``(-pi, pi]`` (``'-pi,pi'``, the theta range)."""
    if wrap == "0,2pi":
        out = torch.remainder(angle, 2 * math.pi)
        # remainder rounds to exactly 2 pi for tiny negative inputs (in float32 already for -1e-8)
        return torch.where(out >= 2 * math.pi, torch.zeros_like(out), out)
    if wrap == "-pi,pi":
        return math.pi - wrap_angle(math.pi - angle, "0,2pi")
    raise ValueError(f"wrap must be one of {WRAPS}; got {wrap!r}")


def rotation_error(R_pred: torch.Tensor, R_gt: torch.Tensor) -> torch.Tensor:
    """Geodesic angle between rotations, ``||logm(R_pred^T R_gt)||_F / sqrt(2)``.

    Computed as ``atan2(|skew|, (tr - 1) / 2)``, which stays accurate near 0 and pi
    (unlike ``arccos``) and has a finite gradient everywhere (0 at identity).

    Args:
        R_pred, R_gt: (..., 3, 3), broadcastable.
    Returns:
        (...) radians in [0, pi].
    """
    if R_pred.shape[-2:] != (3, 3) or R_gt.shape[-2:] != (3, 3):
        raise ValueError(f"expected rotations of shape (..., 3, 3); got {tuple(R_pred.shape)} and {tuple(R_gt.shape)}")
    M = R_pred.transpose(-1, -2) @ R_gt
    trace = M[..., 0, 0] + M[..., 1, 1] + M[..., 2, 2]
    cos_angle = 0.5 * (trace - 1.0)
    axis = torch.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], dim=-1)
    sq = (axis * axis).sum(-1)
    tiny = torch.finfo(sq.dtype).tiny
    sin_angle = 0.5 * torch.sqrt(torch.clamp(sq, min=tiny))
    return torch.atan2(sin_angle, cos_angle)
