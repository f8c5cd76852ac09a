"""The PASCAL3D+ camera: viewpoint annotation -> extrinsics, intrinsics and pixels.

Frames and units (defined here once; see ``docs/conventions.md``):

* object / CAD frame: the mesh's own coordinates, Z up; azimuth 0, elevation 0 looks
  at the object from the CAD -Y axis; growing azimuth moves the camera towards +X.
* camera frame: OpenGL-like, x right, y up, looking down -z. The object origin is at
  ``(0, 0, -distance)``.
* pixel frame: x right, y down, in pixels of the image the principal point refers to.
  Continuous coordinates: pixel column ``j`` covers ``[j, j + 1)``, so its centre is at
  ``j + 0.5`` (the renderer samples there).
* depth: the positive distance along the viewing axis, ``-z_cam``.

A pixel is ``x = px + M f * x_cam / depth``, ``y = py - M f * y_cam / depth`` with the
viewport ``M`` (3000 in PASCAL3D+) and focal ``f`` (1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import torch

from .rotations import pose_to_rotation, rot_x, rot_z

__all__ = ["PascalCamera", "camera_position", "project_points", "PASCAL3D_FOCAL", "PASCAL3D_VIEWPORT"]

#: PASCAL3D+'s intrinsics at full resolution; ``synth --image-scale s`` data uses ``s * 3000``.
PASCAL3D_FOCAL, PASCAL3D_VIEWPORT = 1.0, 3000.0


def camera_position(azimuth, elevation, distance) -> torch.Tensor:
    """Camera centre in the CAD frame, ``d * (cos e sin a, -cos e cos a, sin e)``.

    Args:
        azimuth, elevation, distance: broadcastable (...) tensors.
    Returns:
        (..., 3)
    """
    args = (azimuth, elevation, distance)
    device = next((x.device for x in args if isinstance(x, torch.Tensor)), None)  # plain numbers follow the tensors
    azimuth, elevation, distance = torch.broadcast_tensors(
        *(x if isinstance(x, torch.Tensor) else torch.as_tensor(x, device=device) for x in args)
    )
    ce = torch.cos(elevation)
    return distance[..., None] * torch.stack(
        [ce * torch.sin(azimuth), -ce * torch.cos(azimuth), torch.sin(elevation)], dim=-1
    )


def project_points(
    points: torch.Tensor,
    azimuth,
    elevation,
    theta,
    distance,
    principal,
    focal=PASCAL3D_FOCAL,
    viewport=PASCAL3D_VIEWPORT,
) -> torch.Tensor:
    """Project CAD points to pixels step by step as the PASCAL3D+ toolkit does.

    ``P = diag(M f, M f, -1) [R | -R C]`` with ``R = Rx(e - pi/2) Rz(-a)`` and camera
    centre ``C``; ``(u, v) = (x / z, y / z)``; rotate ``(u, v)`` by ``theta``; flip ``v``;
    add the principal point.

    Args:
        points: (..., N, 3) CAD-frame points.
        azimuth, elevation, theta, distance: (...) radians / CAD units.
        principal: (..., 2) principal point ``(px, py)`` in pixels.
        focal, viewport: (...) or floats.
    Returns:
        (..., N, 2) pixel coordinates ``(x right, y down)``. Points at or behind the
        camera give non-finite or mirrored values, exactly as the toolkit would; use
        :class:`PascalCamera` when that matters.
    """
    points = torch.as_tensor(points)
    like = dict(dtype=points.dtype, device=points.device)
    a, e, t, d, f, m = (torch.as_tensor(v, **like) for v in (azimuth, elevation, theta, distance, focal, viewport))
    principal = torch.as_tensor(principal, **like)
    C = camera_position(a, e, d)  # (..., 3)
    R = rot_x(e - math.pi / 2) @ rot_z(-a)  # (..., 3, 3)
    mf = (m * f)[..., None]
    P = torch.diag_embed(torch.stack([mf[..., 0], mf[..., 0], -torch.ones_like(mf[..., 0])], dim=-1)) @ torch.cat(
        [R, -(R @ C[..., None])], dim=-1
    )  # (..., 3, 4)
    homog = torch.cat([points, torch.ones_like(points[..., :1])], dim=-1)  # (..., N, 4)
    x = homog @ P.transpose(-1, -2)  # (..., N, 3)
    uv = x[..., :2] / x[..., 2:3]
    c, s = torch.cos(t)[..., None], torch.sin(t)[..., None]
    u = c * uv[..., 0] - s * uv[..., 1]
    v = s * uv[..., 0] + c * uv[..., 1]
    return torch.stack([u + principal[..., None, 0], -v + principal[..., None, 1]], dim=-1)


def _batch(x, batch: int | None, like: torch.Tensor) -> torch.Tensor:
    x = torch.as_tensor(x, dtype=like.dtype, device=like.device)
    if batch is not None and x.dim() == 0:
        x = x.expand(batch)
    return x


@dataclass(frozen=True)
class PascalCamera:
    """A batch of B PASCAL3D+ viewpoints, all tensors of shape (B,) (principal: (B, 2)).

    Angles are radians. ``scaled(s)`` gives the same camera for an image resized by
    ``s`` (e.g. ``1/8`` for a stride-8 feature map): principal point and focal scale,
    the viewport stays.

    Example:
        >>> cam = PascalCamera(azimuth=torch.tensor([0.0]), elevation=torch.tensor([0.0]),
        ...                    theta=torch.tensor([0.0]), distance=torch.tensor([5.0]),
        ...                    principal=torch.tensor([[336.0, 128.0]]))
        >>> cam.to_pixels(torch.tensor([[0.0, 0.0, 0.0]]))[0, 0]   # (x, y, depth)
        tensor([336., 128.,   5.])
    """

    azimuth: torch.Tensor
    elevation: torch.Tensor
    theta: torch.Tensor
    distance: torch.Tensor
    principal: torch.Tensor
    focal: torch.Tensor | float = PASCAL3D_FOCAL
    viewport: torch.Tensor | float = PASCAL3D_VIEWPORT

    def __post_init__(self):
        a = torch.as_tensor(self.azimuth)
        if not a.is_floating_point():
            a = a.to(torch.get_default_dtype())
        if a.dim() == 0:
            a = a[None]
        if a.dim() != 1:
            raise ValueError(f"expected azimuth of shape (B,); got {tuple(a.shape)}")
        B = a.shape[0]
        object.__setattr__(self, "azimuth", a)
        for name in ("elevation", "theta", "distance", "focal", "viewport"):
            value = _batch(getattr(self, name), B, a)
            if value.dim() == 0:
                value = value[None]
            if value.shape != (B,):
                raise ValueError(f"expected {name} of shape ({B},); got {tuple(value.shape)}")
            object.__setattr__(self, name, value)
        p = torch.as_tensor(self.principal, dtype=a.dtype, device=a.device)
        if p.dim() == 1:
            p = p.expand(B, 2)
        if p.shape != (B, 2):
            raise ValueError(f"expected principal of shape ({B}, 2); got {tuple(p.shape)}")
        object.__setattr__(self, "principal", p)

    # -- construction and batching ------------------------------------------------------
    @property
    def batch_size(self) -> int:
        return self.azimuth.shape[0]

    def __len__(self) -> int:
        return self.batch_size

    def __getitem__(self, index) -> "PascalCamera":
        if isinstance(index, int):
            index = slice(index, index + 1 if index != -1 else None)
        return PascalCamera(**{f.name: getattr(self, f.name)[index] for f in fields(self)})

    def to(self, *args, **kwargs) -> "PascalCamera":
        return PascalCamera(**{f.name: getattr(self, f.name).to(*args, **kwargs) for f in fields(self)})

    @staticmethod
    def cat(cameras: list["PascalCamera"]) -> "PascalCamera":
        return PascalCamera(**{f.name: torch.cat([getattr(c, f.name) for c in cameras]) for f in fields(PascalCamera)})

    def repeat_interleave(self, repeats: int) -> "PascalCamera":
        """Each camera repeated ``repeats`` times in a row (B -> B * repeats)."""
        return PascalCamera(**{f.name: getattr(self, f.name).repeat_interleave(repeats, dim=0) for f in fields(self)})

    def scaled(self, scale: float) -> "PascalCamera":
        """The camera of the same view in an image resized by ``scale``."""
        return replace(self, principal=self.principal * scale, focal=self.focal * scale)

    # -- extrinsics / intrinsics ----------------------------------------------------------
    @property
    def R_cam_obj(self) -> torch.Tensor:
        """(B, 3, 3) rotation CAD frame -> camera frame (includes theta)."""
        return pose_to_rotation(self.azimuth, self.elevation, self.theta)

    @property
    def t_cam_obj(self) -> torch.Tensor:
        """(B, 3) translation: the object origin in camera coordinates, ``(0, 0, -d)``."""
        zero = torch.zeros_like(self.distance)
        return torch.stack([zero, zero, -self.distance], dim=-1)

    @property
    def center_obj(self) -> torch.Tensor:
        """(B, 3) camera centre in the CAD frame."""
        return camera_position(self.azimuth, self.elevation, self.distance)

    @property
    def focal_pixels(self) -> torch.Tensor:
        """(B,) focal length in pixels, ``viewport * focal``."""
        return self.viewport * self.focal

    @property
    def K(self) -> torch.Tensor:
        """(B, 3, 3) intrinsics for the y-down pixel frame and *depth* ``= -z_cam``:
        ``[x, y, 1] * depth = K @ [x_cam, -y_cam, depth]``."""
        B = self.batch_size
        K = torch.zeros(B, 3, 3, dtype=self.azimuth.dtype, device=self.azimuth.device)
        K[:, 0, 0] = self.focal_pixels
        K[:, 1, 1] = self.focal_pixels
        K[:, 0, 2] = self.principal[:, 0]
        K[:, 1, 2] = self.principal[:, 1]
        K[:, 2, 2] = 1.0
        return K

    def to_camera(self, points_obj: torch.Tensor) -> torch.Tensor:
        """CAD-frame points (N, 3) or (B, N, 3) -> camera frame (B, N, 3)."""
        if points_obj.dim() == 2:
            points_obj = points_obj[None]
        return points_obj @ self.R_cam_obj.transpose(-1, -2) + self.t_cam_obj[:, None, :]

    def to_pixels(self, points_obj: torch.Tensor, min_depth: float = 1e-6) -> torch.Tensor:
        """CAD-frame points (N, 3) or (B, N, 3) -> (B, N, 3) of ``(x_pix, y_pix, depth)``.

        For points with ``depth < min_depth`` (at or behind the camera) the division
        uses ``min_depth`` instead, so the result stays finite (and meaningless): the
        renderer culls every face with such a vertex, and callers can test
        ``depth >= min_depth``.

        The same function as :meth:`to_camera` followed by the pinhole division, fused
        into one autograd node with a closed-form backward (the renderer calls this at
        every optimisation step, where dozens of tiny autograd nodes cost more than the
        arithmetic). Gradients reach every field and the points.
        """
        if points_obj.dim() == 2:
            points_obj = points_obj[None]
        return _ProjectToPixels.apply(
            points_obj,
            self.azimuth,
            self.elevation,
            self.theta,
            self.distance,
            self.focal_pixels,
            self.principal,
            float(min_depth),
        )


def _rotation_and_derivatives(azimuth, elevation, theta, with_derivatives: bool):
    """``R = Rz(theta) Rx(elevation - pi/2) Rz(-azimuth)`` (B, 3, 3) in closed form, and
    optionally its derivatives with respect to the three angles (each (B, 3, 3))."""
    ca, sa = torch.cos(azimuth), torch.sin(azimuth)
    ce, se = torch.cos(elevation), torch.sin(elevation)
    ct, st = torch.cos(theta), torch.sin(theta)
    zero = torch.zeros_like(ca)
    # M = Rx(e - pi/2) Rz(-a); R = Rz(theta) M
    M = torch.stack([ca, sa, zero, -se * sa, se * ca, ce, ce * sa, -ce * ca, se], -1).view(-1, 3, 3)
    Rz = torch.stack([ct, -st, zero, st, ct, zero, zero, zero, torch.ones_like(ca)], -1).view(-1, 3, 3)
    R = Rz @ M
    if not with_derivatives:
        return R, None
    dM_da = torch.stack([-sa, ca, zero, -se * ca, -se * sa, zero, ce * ca, ce * sa, zero], -1).view(-1, 3, 3)
    dM_de = torch.stack([zero, zero, zero, -ce * sa, ce * ca, -se, -se * sa, se * ca, ce], -1).view(-1, 3, 3)
    dRz_dt = torch.stack([-st, -ct, zero, ct, -st, zero, zero, zero, zero], -1).view(-1, 3, 3)
    return R, (Rz @ dM_da, Rz @ dM_de, dRz_dt @ M)


class _ProjectToPixels(torch.autograd.Function):
    """(B or 1, N, 3) CAD points -> (B, N, 3) ``(x_pix, y_pix, depth)``; see ``to_pixels``."""

    @staticmethod
    def forward(ctx, points, azimuth, elevation, theta, distance, focal_pixels, principal, min_depth):
        R, _ = _rotation_and_derivatives(azimuth, elevation, theta, False)
        cam = torch.matmul(points, R.transpose(-1, -2))  # (B, N, 3)
        cam_x, cam_y = cam[..., 0], cam[..., 1]
        depth = distance[:, None] - cam[..., 2]  # -(z_cam), z_cam = (R p)_z - d
        safe = depth.clamp(min=min_depth)
        scale = focal_pixels[:, None] / safe
        out = torch.stack([principal[:, None, 0] + scale * cam_x, principal[:, None, 1] - scale * cam_y, depth], -1)
        ctx.save_for_backward(points, azimuth, elevation, theta, distance, focal_pixels, principal, cam, safe, depth)
        ctx.min_depth = min_depth
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable  # the closed form is first-order only
    def backward(ctx, grad):
        points, azimuth, elevation, theta, distance, focal_pixels, principal, cam, safe, depth = ctx.saved_tensors
        need = ctx.needs_input_grad
        gx, gy, gdepth = grad.unbind(-1)
        cam_x, cam_y = cam[..., 0], cam[..., 1]
        inv = 1.0 / safe
        fp = focal_pixels[:, None]
        # x = px + fp cx / safe, y = py - fp cy / safe, depth = d - cz
        g_cx = gx * fp * inv
        g_cy = -gy * fp * inv
        g_safe = (gy * cam_y - gx * cam_x) * fp * inv * inv
        g_depth = gdepth + torch.where(depth >= ctx.min_depth, g_safe, torch.zeros_like(g_safe))
        g_cam = torch.stack([g_cx, g_cy, -g_depth], -1)  # (B, N, 3)
        g_points = g_a = g_e = g_t = g_d = g_fp = g_pp = None
        R, dR = _rotation_and_derivatives(azimuth, elevation, theta, any(need[1:4]))
        if need[0]:
            g_points = g_cam @ R
        if any(need[1:4]):
            g_R = g_cam.transpose(-1, -2) @ points  # (B, 3, 3): sum_n g_cam[n] (x) p[n]
            g_a, g_e, g_t = ((g_R * d).sum((-1, -2)) for d in dR)
        if need[4]:
            g_d = g_depth.sum(-1)
        if need[5]:
            g_fp = ((gx * cam_x - gy * cam_y) * inv).sum(-1)
        if need[6]:
            g_pp = torch.stack([gx.sum(-1), gy.sum(-1)], -1)
        # broadcast inputs (one point set for B cameras, one camera for B point sets): sum
        # each gradient back to its input's shape
        inputs = (points, azimuth, elevation, theta, distance, focal_pixels, principal)
        grads = [g_points, g_a, g_e, g_t, g_d, g_fp, g_pp]
        grads = [g if g is None or g.shape == x.shape else g.sum_to_size(x.shape) for g, x in zip(grads, inputs)]
        return (*grads, None)
