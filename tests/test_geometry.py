"""Convention pins, round trips and gradients for nemopose.geometry."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from nemopose.geometry import (
    PascalCamera,
    camera_position,
    pose_to_rotation,
    project_points,
    rotation_error,
    rotation_to_pose,
    wrap_angle,
)

D = math.pi / 180


def cam(a=0.0, e=0.0, t=0.0, d=5.0, p=(100.0, 50.0), dtype=torch.float64):
    f = lambda x: torch.tensor([x], dtype=dtype)  # noqa: E731
    return PascalCamera(f(a), f(e), f(t), f(d), torch.tensor([p], dtype=dtype))


def pix(camera, point):
    return camera.to_pixels(torch.tensor([point], dtype=torch.float64))[0, 0]


# ---- convention pins (each sign worked out by hand from the PASCAL3D+ camera, docs/conventions.md) -------------


def test_camera_centre_signs():
    assert torch.allclose(camera_position(0.0, 0.0, 5.0), torch.tensor([0.0, -5.0, 0.0]), atol=1e-6)
    assert torch.allclose(camera_position(90 * D, 0.0, 5.0), torch.tensor([5.0, 0.0, 0.0]), atol=1e-6)
    assert torch.allclose(camera_position(0.0, 90 * D, 5.0), torch.tensor([0.0, 0.0, 5.0]), atol=1e-6)


def test_camera_centre_plain_numbers_follow_the_tensors_device():
    # "meta" stands in for CUDA: a Python distance must not become a CPU tensor beside it
    az = torch.zeros(4, device="meta")
    C = camera_position(az, az, 5.0)
    assert C.device.type == "meta" and C.shape == (4, 3)


def test_object_origin_lands_on_principal_point_at_depth_d():
    c = cam(a=37 * D, e=12 * D, t=5 * D, d=4.0)
    assert torch.allclose(
        c.to_camera(torch.zeros(1, 3, dtype=torch.float64))[0, 0], torch.tensor([0, 0, -4.0], dtype=torch.float64)
    )
    assert torch.allclose(pix(c, [0, 0, 0]), torch.tensor([100.0, 50.0, 4.0], dtype=torch.float64))


def test_azimuth_zero_x_right_z_up():
    c = cam()
    # 0.1 CAD units at distance 5 with M f = 3000 -> 60 pixels
    assert torch.allclose(pix(c, [0.1, 0, 0]), torch.tensor([160.0, 50.0, 5.0], dtype=torch.float64))
    assert torch.allclose(pix(c, [0, 0, 0.1]), torch.tensor([100.0, -10.0, 5.0], dtype=torch.float64))
    # CAD -Y points at the camera: closer
    assert pix(c, [0, -1.0, 0])[2] == pytest.approx(4.0)


def test_azimuth_90_camera_on_plus_x():
    c = cam(a=90 * D)
    assert pix(c, [1.0, 0, 0])[2] == pytest.approx(4.0)  # +X towards the camera
    assert pix(c, [0, 0.1, 0])[0] == pytest.approx(160.0)  # +Y now goes to image right


def test_positive_elevation_looks_from_above():
    c = cam(e=30 * D)
    assert pix(c, [0, 0, 1.0])[2] < 5.0  # the top is closer
    # the near side (-Y) of the ground plane moves down the image
    assert pix(c, [0, -0.1, 0])[1] > 50.0


def test_positive_theta_turns_counter_clockwise_on_screen():
    c = cam(t=90 * D)
    # image right (+X at a=0) turns to image up (smaller y)
    p = pix(c, [0.1, 0, 0])
    assert torch.allclose(p[:2], torch.tensor([100.0, -10.0], dtype=torch.float64), atol=1e-9)


def test_rotation_formula_matches_factors():
    a, e, t = torch.tensor(0.3), torch.tensor(-0.2), torch.tensor(0.1)
    R = pose_to_rotation(a, e, t)
    Rz = lambda p: torch.tensor([[math.cos(p), -math.sin(p), 0], [math.sin(p), math.cos(p), 0], [0, 0, 1]])  # noqa: E731
    Rx = lambda p: torch.tensor([[1, 0, 0], [0, math.cos(p), -math.sin(p)], [0, math.sin(p), math.cos(p)]])  # noqa: E731
    assert torch.allclose(R, Rz(0.1) @ Rx(-0.2 - math.pi / 2) @ Rz(-0.3), atol=1e-6)


# ---- agreement of the toolkit projection with the camera -----------------------------


@settings(max_examples=40, deadline=None)
@given(
    a=st.floats(0, 2 * math.pi),
    e=st.floats(-1.2, 1.2),
    t=st.floats(-0.6, 0.6),
    d=st.floats(2.0, 20.0),
    px=st.floats(0, 1000),
    py=st.floats(0, 1000),
    f=st.floats(0.5, 2.0),
    m=st.floats(500, 4000),
)
def test_project_points_matches_camera(a, e, t, d, px, py, f, m):
    pts = torch.rand(7, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1)) - 0.5
    c = PascalCamera(
        torch.tensor([a], dtype=torch.float64),
        torch.tensor([e]),
        torch.tensor([t]),
        torch.tensor([d]),
        torch.tensor([[px, py]]),
        torch.tensor([f]),
        torch.tensor([m]),
    )
    ours = c.to_pixels(pts)[0, :, :2]
    toolkit = project_points(pts, a, e, t, d, torch.tensor([px, py]), f, m).to(torch.float64)
    assert torch.allclose(ours, toolkit, atol=1e-6 * max(1.0, m * f / d))


def test_scaled_camera_scales_pixels():
    c = cam(a=1.0, e=0.3, t=0.2, p=(336.0, 128.0))
    pts = torch.rand(5, 3, dtype=torch.float64) - 0.5
    full = c.to_pixels(pts)
    eighth = c.scaled(1 / 8).to_pixels(pts)
    assert torch.allclose(eighth[..., :2], full[..., :2] / 8)
    assert torch.allclose(eighth[..., 2], full[..., 2])


def test_points_behind_camera_are_finite():
    c = cam(d=2.0)
    pts = torch.tensor([[0.0, -2.0, 0.0], [0.0, -3.0, 0.1]], dtype=torch.float64)  # at and behind the camera
    out = c.to_pixels(pts)
    assert torch.isfinite(out).all()
    assert (out[0, :, 2] <= 0).all()


def test_camera_shape_errors():
    with pytest.raises(ValueError, match="principal"):
        PascalCamera(torch.zeros(2), torch.zeros(2), torch.zeros(2), torch.ones(2), torch.zeros(3, 2))
    with pytest.raises(ValueError, match="elevation"):
        PascalCamera(torch.zeros(2), torch.zeros(3), torch.zeros(2), torch.ones(2), torch.zeros(2))


def test_camera_batching_helpers():
    c = PascalCamera(torch.arange(3.0), torch.zeros(3), torch.zeros(3), torch.ones(3) * 5, torch.zeros(2))
    assert c[1].azimuth.tolist() == [1.0]
    assert len(PascalCamera.cat([c, c[0:1]])) == 4
    assert c.repeat_interleave(2).azimuth.tolist() == [0.0, 0.0, 1.0, 1.0, 2.0, 2.0]
    assert c.K.shape == (3, 3, 3) and c.K[0, 0, 0] == 3000.0


# ---- rotation_to_pose -------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(a=st.floats(0, 2 * math.pi - 1e-6), e=st.floats(-1.5, 1.5), t=st.floats(-3.1, 3.1))
def test_rotation_to_pose_round_trip(a, e, t):
    R = pose_to_rotation(
        torch.tensor(a, dtype=torch.float64), torch.tensor(e, dtype=torch.float64), torch.tensor(t, dtype=torch.float64)
    )
    a2, e2, t2 = rotation_to_pose(R)
    assert 0 <= a2 < 2 * math.pi
    assert torch.allclose(pose_to_rotation(a2, e2, t2), R, atol=1e-9)
    assert e2 == pytest.approx(e, abs=1e-9)


@pytest.mark.parametrize("e", [math.pi / 2, -math.pi / 2])
def test_rotation_to_pose_gimbal_lock_is_finite_and_consistent(e):
    R = pose_to_rotation(
        torch.tensor(0.7, dtype=torch.float64),
        torch.tensor(e, dtype=torch.float64),
        torch.tensor(0.2, dtype=torch.float64),
    )
    a2, e2, t2 = rotation_to_pose(R)
    assert all(torch.isfinite(x) for x in (a2, e2, t2))
    assert t2 == 0.0 and e2 == pytest.approx(e)
    assert torch.allclose(pose_to_rotation(a2, e2, t2), R, atol=1e-9)


def test_rotation_to_pose_batched_and_float32():
    g = torch.Generator().manual_seed(0)
    a = torch.rand(4, 5, generator=g) * 6.28
    e = (torch.rand(4, 5, generator=g) - 0.5) * 2.8
    t = (torch.rand(4, 5, generator=g) - 0.5) * 2
    R = pose_to_rotation(a, e, t)
    a2, e2, t2 = rotation_to_pose(R)
    assert a2.shape == (4, 5)
    assert torch.allclose(pose_to_rotation(a2, e2, t2), R, atol=1e-5)


@settings(max_examples=80, deadline=None)
@given(
    x=st.floats(-50, 50),
    wrap=st.sampled_from(["0,2pi", "-pi,pi"]),
    dtype=st.sampled_from([torch.float32, torch.float64]),
)
def test_wrap_angle_lands_in_its_interval_and_keeps_the_angle(x, wrap, dtype):
    w = float(wrap_angle(torch.tensor(x, dtype=dtype), wrap))
    assert (0.0 <= w < 2 * math.pi) if wrap == "0,2pi" else (-math.pi < w <= math.pi)
    turns = (w - x) / (2 * math.pi)
    assert turns == pytest.approx(round(turns), abs=1e-5 if dtype == torch.float32 else 1e-12)


def test_wrap_angle_tiny_negative_angles_do_not_round_up_to_2pi():
    # remainder alone gives exactly 2 pi here (float32 at -1e-8, float64 at -1e-20)
    for x, dtype in ((-1e-8, torch.float32), (-1e-20, torch.float64)):
        assert float(torch.remainder(torch.tensor(x, dtype=dtype), 2 * math.pi)) >= 2 * math.pi
        assert 0.0 <= float(wrap_angle(torch.tensor(x, dtype=dtype))) < 2 * math.pi
    assert -math.pi < float(wrap_angle(torch.tensor(-1e-20, dtype=torch.float64), "-pi,pi")) <= math.pi


def test_rotation_to_pose_shape_error():
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
        rotation_to_pose(torch.zeros(4, 3))


# ---- rotation_error -----------------------------------------------------------------------


def _axis_angle(axis, angle):
    axis = torch.nn.functional.normalize(torch.tensor(axis, dtype=torch.float64), dim=0)
    K = torch.tensor([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]], dtype=torch.float64)
    return torch.eye(3, dtype=torch.float64) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


@pytest.mark.parametrize("angle", [0.0, 1e-7, 1e-3, 0.5, 2.0, math.pi - 1e-3, math.pi - 1e-7])
def test_rotation_error_accurate_everywhere(angle):
    R0 = pose_to_rotation(
        torch.tensor(0.4, dtype=torch.float64),
        torch.tensor(0.2, dtype=torch.float64),
        torch.tensor(-0.1, dtype=torch.float64),
    )
    R1 = R0 @ _axis_angle([0.3, -0.5, 0.8], angle)
    assert rotation_error(R0, R1).item() == pytest.approx(angle, abs=1e-12, rel=1e-9)


def test_rotation_error_matches_logm_definition():
    import scipy.linalg

    g = torch.Generator().manual_seed(3)
    for _ in range(5):
        a, e, t = torch.rand(3, generator=g, dtype=torch.float64) * torch.tensor([6.28, 1.0, 1.0], dtype=torch.float64)
        R1 = pose_to_rotation(a, e, t)
        R2 = pose_to_rotation(a + 0.3, e - 0.2, t + 0.1)
        L = scipy.linalg.logm((R1.T @ R2).numpy())
        assert rotation_error(R1, R2).item() == pytest.approx(
            float(abs(L).__pow__(2).sum() ** 0.5 / math.sqrt(2)), abs=1e-9
        )


def test_rotation_error_gradient_finite_at_identity_and_pi():
    for angle in (0.0, math.pi):
        R = _axis_angle([0, 0, 1], angle).requires_grad_(True)
        err = rotation_error(torch.eye(3, dtype=torch.float64), R)
        (g,) = torch.autograd.grad(err, R)
        assert torch.isfinite(g).all()


# ---- float64 gradcheck ---------------------------------------------------------------------


def test_gradcheck_pose_to_rotation():
    x = torch.tensor([0.3, -0.4, 0.2], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda v: pose_to_rotation(v[0], v[1], v[2]), (x,))


def test_gradcheck_rotation_to_pose():
    R = pose_to_rotation(
        torch.tensor(1.1, dtype=torch.float64),
        torch.tensor(0.3, dtype=torch.float64),
        torch.tensor(0.2, dtype=torch.float64),
    )
    R = R.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda M: torch.stack(rotation_to_pose(M)), (R,))


def test_gradcheck_rotation_error():
    x = torch.tensor([0.3, -0.4, 0.2], dtype=torch.float64, requires_grad=True)
    R_gt = pose_to_rotation(
        torch.tensor(0.5, dtype=torch.float64),
        torch.tensor(0.1, dtype=torch.float64),
        torch.tensor(0.0, dtype=torch.float64),
    )
    assert torch.autograd.gradcheck(lambda v: rotation_error(pose_to_rotation(v[0], v[1], v[2]), R_gt), (x,))


def test_gradcheck_projection_and_camera():
    pts = (torch.rand(6, 3, dtype=torch.float64) - 0.5).requires_grad_(True)
    pose = torch.tensor([0.7, 0.2, 0.1, 5.0], dtype=torch.float64, requires_grad=True)
    principal = torch.tensor([30.0, 20.0], dtype=torch.float64)

    def camera_pixels(p, v):
        c = PascalCamera(p[0:1], p[1:2], p[2:3], p[3:4], principal[None])
        return c.to_pixels(v)

    def toolkit_pixels(p, v):
        return project_points(v, p[0], p[1], p[2], p[3], principal)

    assert torch.autograd.gradcheck(camera_pixels, (pose, pts))
    assert torch.autograd.gradcheck(toolkit_pixels, (pose, pts))


def _composed_pixels(c: PascalCamera, v: torch.Tensor, min_depth: float = 1e-6) -> torch.Tensor:
    """to_pixels written as its definition: to_camera, then the pinhole division."""
    cam = c.to_camera(v)
    depth = -cam[..., 2]
    safe = depth.clamp(min=min_depth)
    fp = c.focal_pixels[:, None]
    return torch.stack(
        [c.principal[:, None, 0] + fp * cam[..., 0] / safe, c.principal[:, None, 1] - fp * cam[..., 1] / safe, depth],
        -1,
    )


@pytest.mark.parametrize("shared_points", [True, False])
def test_fused_to_pixels_equals_composition_with_gradients(shared_points):
    # every camera field and the points get the composition's gradient, including points
    # behind the camera (the clamped branch) and a shared (N, 3) point set
    g = torch.Generator().manual_seed(3)
    B, N = 4, 7
    fields = dict(
        azimuth=torch.rand(B, generator=g, dtype=torch.float64) * 6.0,
        elevation=torch.rand(B, generator=g, dtype=torch.float64) - 0.5,
        theta=torch.randn(B, generator=g, dtype=torch.float64) * 0.3,
        distance=torch.tensor([5.0, 4.0, 0.3, 6.0], dtype=torch.float64),  # camera 2 sits inside the points
        principal=torch.rand(B, 2, generator=g, dtype=torch.float64) * 50,
        focal=torch.rand(B, generator=g, dtype=torch.float64) + 0.5,
        viewport=torch.full((B,), 300.0, dtype=torch.float64),
    )
    shape = (N, 3) if shared_points else (B, N, 3)
    pts = torch.randn(*shape, generator=g, dtype=torch.float64)
    up = torch.randn(B, N, 3, generator=g, dtype=torch.float64)
    results = []
    for fn in (lambda c, v: c.to_pixels(v), _composed_pixels):
        leaves = {k: v.clone().requires_grad_(True) for k, v in fields.items()}
        v = pts.clone().requires_grad_(True)
        out = fn(PascalCamera(**leaves), v)
        grads = torch.autograd.grad((out * up).sum(), [v, *leaves.values()])
        results.append((out, grads))
    (out_a, grads_a), (out_b, grads_b) = results
    assert (out_b[..., 2] < 1e-6).any(), "the case must include points behind the camera"
    assert torch.allclose(out_a, out_b, rtol=1e-12, atol=1e-9)
    for ga, gb in zip(grads_a, grads_b):
        assert torch.allclose(ga, gb, rtol=1e-9, atol=1e-9)


def test_gradcheck_to_pixels_all_fields():
    pts = (torch.rand(5, 3, dtype=torch.float64) - 0.5).requires_grad_(True)
    pose = torch.tensor(
        [[0.7, 0.2, 0.1, 5.0, 30.0, 20.0, 1.2], [2.0, -0.3, -0.2, 4.0, 10.0, 12.0, 0.8]],
        dtype=torch.float64,
        requires_grad=True,
    )

    def pixels(p, v):
        c = PascalCamera(p[:, 0], p[:, 1], p[:, 2], p[:, 3], p[:, 4:6], p[:, 6], 100.0)
        return c.to_pixels(v)

    assert torch.autograd.gradcheck(pixels, (pose, pts))


def test_fused_to_pixels_one_camera_many_point_sets():
    # a batch-1 camera broadcast over (B, N, 3) points: every field's gradient keeps its shape
    g = torch.Generator().manual_seed(4)
    fields = dict(
        azimuth=torch.tensor([0.4]),
        elevation=torch.tensor([0.2]),
        theta=torch.tensor([0.1]),
        distance=torch.tensor([5.0]),
        principal=torch.tensor([[30.0, 20.0]]),
        focal=torch.tensor([1.1]),
        viewport=torch.tensor([300.0]),
    )
    fields = {k: v.double() for k, v in fields.items()}
    pts = torch.randn(3, 6, 3, generator=g, dtype=torch.float64)
    up = torch.randn(3, 6, 3, generator=g, dtype=torch.float64)
    results = []
    for fn in (lambda c, v: c.to_pixels(v), _composed_pixels):
        leaves = {k: v.clone().requires_grad_(True) for k, v in fields.items()}
        v = pts.clone().requires_grad_(True)
        grads = torch.autograd.grad((fn(PascalCamera(**leaves), v) * up).sum(), [v, *leaves.values()])
        results.append(grads)
    for ga, gb in zip(*results):
        assert ga.shape == gb.shape and torch.allclose(ga, gb, rtol=1e-9, atol=1e-9)
