"""The fast rasterizer paths against the dense reference, gradients, and pins."""

import math
import os

import pytest
import torch
import trimesh

from nemopose.geometry import PascalCamera
from nemopose.mesh import cuboid_mesh
from nemopose.render import (
    interpolate,
    interpolate_channels_first,
    pack_meshes,
    rasterize,
    rasterize_mesh,
    rasterize_reference,
    render_features,
    vertex_visibility,
)

FAST = ["numba", "torch"]


def _backends(device):
    return ["torch"] if device.type != "cpu" else FAST


def assert_fragments_match(fast, ref, points_pix, faces, atol=1e-4):
    """pix_to_face equal except at exact ties; bary / depth close where both agree."""
    fast = type(fast)(fast.pix_to_face, fast.bary.to(ref.bary.dtype), fast.depth.to(ref.depth.dtype))
    same = fast.pix_to_face == ref.pix_to_face
    if not same.all():
        # every disagreement must be a tie: both faces cover the pixel at (nearly) equal depth
        b, i, j = torch.nonzero(~same, as_tuple=True)
        assert ((fast.pix_to_face[b, i, j] >= 0) & (ref.pix_to_face[b, i, j] >= 0)).all(), "coverage differs"
        dz = (fast.depth[b, i, j] - ref.depth[b, i, j]).abs()
        assert (dz <= 1e-4 * ref.depth[b, i, j].abs().clamp(min=1)).all(), "a non-tie pixel picked another face"
        assert same.float().mean() > 0.99
    assert torch.allclose(fast.bary[same], ref.bary[same], atol=atol)
    assert torch.allclose(fast.depth[same], ref.depth[same], atol=atol, rtol=1e-5)


def screen(points, device, dtype=torch.float64):
    return torch.tensor(points, dtype=dtype, device=device)[None]


# ---- a hand-written expected raster pins the image axes ------------------------------------


def test_asymmetric_triangle_hand_raster(device):
    # corners at (x, y): (1.2, 1.3), (7.7, 2.1), (3.1, 8.6); y grows downwards, x to the right;
    # a pixel is drawn when its centre (j + 0.5, i + 0.5) is inside
    expected = torch.tensor(
        [
            [0, 0, 0, 0, 0, 0, 0, 0, 0, 0],
            [0, 1, 1, 0, 0, 0, 0, 0, 0, 0],
            [0, 0, 1, 1, 1, 1, 1, 0, 0, 0],
            [0, 0, 1, 1, 1, 1, 1, 0, 0, 0],
            [0, 0, 1, 1, 1, 1, 0, 0, 0, 0],
            [0, 0, 1, 1, 1, 0, 0, 0, 0, 0],
            [0, 0, 0, 1, 1, 0, 0, 0, 0, 0],
            [0, 0, 0, 1, 0, 0, 0, 0, 0, 0],
            [0, 0, 0, 0, 0, 0, 0, 0, 0, 0],
            [0, 0, 0, 0, 0, 0, 0, 0, 0, 0],
        ],
        dtype=torch.bool,
    )
    pts = screen([[1.2, 1.3, 2.0], [7.7, 2.1, 3.0], [3.1, 8.6, 4.0]], device)
    faces = torch.tensor([[0, 1, 2]], device=device)
    for backend in _backends(device) + ["reference"]:
        frag = (
            rasterize_reference(pts, faces, (10, 10))
            if backend == "reference"
            else rasterize(pts, faces, (10, 10), backend=backend)
        )
        assert torch.equal(frag.mask[0].cpu(), expected), backend
    # reversing the winding changes nothing (no backface culling)
    frag = rasterize(pts, faces.flip(1), (10, 10))
    assert torch.equal(frag.mask[0].cpu(), expected)


def test_barycentrics_are_perspective_correct():
    # a triangle whose corners are at different depths: the interpolated 1/depth is
    # linear in screen space, the barycentrics of the 3D point reproduce the pixel
    pts = screen([[0.0, 0.0, 1.0], [16.0, 0.0, 4.0], [0.0, 16.0, 2.0]], "cpu")
    frag = rasterize(pts, torch.tensor([[0, 1, 2]]), (16, 16))
    i, j = 3, 5
    px, py = j + 0.5, i + 0.5
    l1, l2 = px / 16, py / 16  # screen-space weights of corners 1 and 2
    l0 = 1 - l1 - l2
    inv_z = l0 / 1.0 + l1 / 4.0 + l2 / 2.0
    assert frag.depth[0, i, j].item() == pytest.approx(1 / inv_z)
    expected = torch.tensor([l0 / 1.0, l1 / 4.0, l2 / 2.0], dtype=torch.float64) / inv_z
    assert torch.allclose(frag.bary[0, i, j], expected)


# ---- fast paths against the reference ------------------------------------------------------


def _overlapping(device):
    pts = screen(
        [
            [2, 2, 5.0],
            [28, 4, 5.0],
            [10, 26, 5.0],
            [1, 20, 3.0],
            [30, 22, 7.0],
            [16, 1, 4.0],
            [5, 5, 6.0],
            [25, 25, 2.0],
            [3, 28, 6.0],
        ],
        device,
    )
    faces = torch.tensor([[0, 1, 2], [3, 4, 5], [6, 7, 8]], device=device)
    return pts, faces, (30, 32)


def _camera(B, device, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    return PascalCamera(
        (torch.rand(B, generator=g) * 2 * math.pi).to(dtype),
        ((torch.rand(B, generator=g) - 0.3) * 1.2).to(dtype),
        ((torch.rand(B, generator=g) - 0.5) * 0.6).to(dtype),
        (4.0 + torch.rand(B, generator=g)).to(dtype),
        torch.tensor([21.0, 16.0], dtype=dtype),
        1.0,
        200.0,
    ).to(device)


def _sphere(device, dtype=torch.float64):
    s = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    return torch.tensor(s.vertices, dtype=dtype, device=device), torch.tensor(s.faces, dtype=torch.int64, device=device)


def _cuboid(device, dtype=torch.float64, target_vertices=300):
    m = cuboid_mesh(torch.tensor([-0.3, -0.6, -0.2]), torch.tensor([0.3, 0.6, 0.2]), target_vertices=target_vertices)
    return m.vertices.to(device=device, dtype=dtype), m.faces.to(device)


@pytest.mark.parametrize("case", ["single", "overlapping", "sphere", "cuboid"])
def test_fast_paths_match_reference(case, device):
    if case == "single":
        pts, faces, size = (
            screen([[1.2, 1.3, 2.0], [17.7, 4.1, 3.0], [6.1, 18.6, 4.0]], device),
            torch.tensor([[0, 1, 2]], device=device),
            (20, 21),
        )
    elif case == "overlapping":
        pts, faces, size = _overlapping(device)
    else:
        verts, faces = _sphere(device) if case == "sphere" else _cuboid(device)
        size = (32, 42)
        pts = _camera(3, device).to_pixels(verts)
    ref = rasterize_reference(pts, faces, size)
    assert ref.mask.any()
    for backend in _backends(device):
        assert_fragments_match(rasterize(pts, faces, size, backend=backend), ref, pts, faces)


def test_overlapping_triangles_nearest_wins():
    pts, faces, size = _overlapping("cpu")
    frag = rasterize(pts, faces, size)
    # face 2 is nearest (depth 2) near its corner (25, 25); face 1 (depth 3) near (1, 20)
    assert frag.pix_to_face[0, 24, 23] == 2
    assert frag.pix_to_face[0, 19, 2] == 1


def test_faces_crossing_near_plane_are_culled(device):
    # face 0 has one corner behind the camera; face 1 lies behind everything but is valid
    pts = screen(
        [[2, 2, 1.0], [20, 3, -1.0], [5, 18, 2.0], [0.1, 0.2, 9.0], [24.3, 0.1, 9.0], [0.2, 24.4, 9.0]], device
    )
    faces = torch.tensor([[0, 1, 2], [3, 4, 5]], device=device)
    ref = rasterize_reference(pts, faces, (24, 24))
    for backend in _backends(device):
        frag = rasterize(pts, faces, (24, 24), backend=backend)
        assert_fragments_match(frag, ref, pts, faces)
        assert not (frag.pix_to_face == 0).any()
        assert (frag.pix_to_face == 1).any()
        assert torch.isfinite(frag.bary).all() and torch.isfinite(frag.depth).all()


def test_camera_inside_mesh_gives_no_nan(device):
    verts, faces = _sphere(device)
    c = _camera(2, device)
    c = PascalCamera(
        c.azimuth,
        c.elevation,
        c.theta,
        torch.full((2,), 0.1, dtype=torch.float64, device=device),
        c.principal,
        c.focal,
        c.viewport,
    )
    out, mask = render_features(
        verts, faces, torch.randn(verts.shape[0], 4, dtype=torch.float64, device=device), c, (20, 20)
    )
    assert torch.isfinite(out).all()


@pytest.mark.parametrize("seed", range(4))
def test_random_triangle_soup_matches_reference(seed):
    g = torch.Generator().manual_seed(seed)
    n = 40
    pts = torch.rand(2, 3 * n, 3, generator=g, dtype=torch.float64) * torch.tensor(
        [40.0, 30.0, 5.0], dtype=torch.float64
    ) + torch.tensor([-4.0, -3.0, 0.5], dtype=torch.float64)
    faces = torch.arange(3 * n).reshape(n, 3)
    ref = rasterize_reference(pts, faces, (30, 36))
    for backend in FAST:
        assert_fragments_match(rasterize(pts, faces, (30, 36), backend=backend), ref, pts, faces)


def test_float32_inputs_match_reference():
    verts, faces = _cuboid("cpu", torch.float32)
    pts = _camera(2, "cpu", torch.float32).to_pixels(verts)
    ref = rasterize_reference(pts.double(), faces, (32, 42))
    for backend in FAST:
        frag = rasterize(pts, faces, (32, 42), backend=backend)
        assert frag.bary.dtype == torch.float32
        assert_fragments_match(frag, ref, pts, faces, atol=1e-3)


# ---- gradients ----------------------------------------------------------------------------


def _vjp(frag, pts, g_bary, g_depth):
    (grad,) = torch.autograd.grad((frag.bary * g_bary).sum() + (frag.depth * g_depth).sum(), pts)
    return grad


@pytest.mark.parametrize("case", ["overlapping", "cuboid"])
def test_gradients_match_reference(case, device):
    if case == "overlapping":
        pts0, faces, size = _overlapping(device)
    else:
        verts, faces = _cuboid(device)
        size = (32, 42)
        pts0 = _camera(2, device).to_pixels(verts)
    g = torch.Generator().manual_seed(5)
    g_bary = torch.randn(pts0.shape[0], *size, 3, generator=g, dtype=torch.float64).to(device)
    g_depth = torch.randn(pts0.shape[0], *size, generator=g, dtype=torch.float64).to(device)
    pts = pts0.detach().clone().requires_grad_(True)
    ref = rasterize_reference(pts, faces, size)
    expected = _vjp(ref, pts, g_bary, g_depth)
    for backend in _backends(device):
        frag = rasterize(pts, faces, size, backend=backend)
        assert torch.equal(frag.pix_to_face, ref.pix_to_face)
        assert torch.allclose(_vjp(frag, pts, g_bary, g_depth), expected, atol=1e-8)


@pytest.mark.parametrize("backend", FAST)
def test_gradcheck_render_features_wrt_pose_and_features(backend):
    verts, faces = _cuboid("cpu", target_vertices=60)
    feats = torch.randn(verts.shape[0], 3, dtype=torch.float64, requires_grad=True)
    pose = torch.tensor([0.6, 0.3, 0.1, 4.5], dtype=torch.float64, requires_grad=True)

    def render(p, f):
        c = PascalCamera(p[0:1], p[1:2], p[2:3], p[3:4], torch.tensor([[10.0, 8.0]], dtype=torch.float64), 1.0, 100.0)
        out, _ = render_features(verts, faces, f, c, (16, 20), backend=backend)
        return out

    assert torch.autograd.gradcheck(render, (pose, feats), eps=1e-6, atol=1e-5, fast_mode=True)


def test_gradcheck_vertex_positions():
    verts, faces = _cuboid("cpu", target_vertices=60)
    verts = verts.clone().requires_grad_(True)
    feats = torch.randn(verts.shape[0], 2, dtype=torch.float64)
    c = _camera(1, "cpu")

    def render(v):
        return render_features(v, faces, feats, c, (32, 42))[0]

    assert torch.autograd.gradcheck(render, (verts,), eps=1e-6, atol=1e-5, fast_mode=True)


# ---- interpolation and batching ---------------------------------------------------------------


def test_interpolation_backends_agree_with_gradients():
    verts, faces = _cuboid("cpu")
    pts = _camera(3, "cpu").to_pixels(verts).requires_grad_(True)
    feats = torch.randn(verts.shape[0], 16, dtype=torch.float64, requires_grad=True)
    # 16 and 13 channels: whole blocks of the kernels' transposes, and a remainder
    per_image = torch.randn(3, verts.shape[0], 13, dtype=torch.float64, requires_grad=True)
    up = torch.randn(3, 32, 42, 16, dtype=torch.float64)
    up2 = torch.randn(3, 32, 42, 13, dtype=torch.float64)
    results = []
    for backend in FAST:
        frag = rasterize(pts, faces, (32, 42), backend=backend)
        a = interpolate(frag, faces, feats, backend=backend)
        b = interpolate(frag, faces, per_image, backend=backend)
        grads = torch.autograd.grad((a * up).sum() + (b * up2).sum(), [pts, feats, per_image])
        results.append((a, b, grads))
        assert (a[~frag.mask] == 0).all()
    (a0, b0, g0), (a1, b1, g1) = results
    assert torch.allclose(a0, a1) and torch.allclose(b0, b1)
    for x, y in zip(g0, g1):
        assert torch.allclose(x, y, atol=1e-9)
    # the per-image table of image 1 equals the shared table when it is the same
    frag = rasterize(pts, faces, (32, 42))
    same = interpolate(frag, faces, feats.detach()[None].expand(3, -1, -1).contiguous())
    assert torch.allclose(same, interpolate(frag, faces, feats.detach()))


def test_interpolated_feature_at_vertex_pixel():
    # a big triangle with one-hot features: at a pixel the output equals its barycentrics
    pts = screen([[0.0, 0.0, 2.0], [30.0, 0.0, 3.0], [0.0, 30.0, 5.0]], "cpu")
    faces = torch.tensor([[0, 1, 2]])
    frag = rasterize(pts, faces, (20, 20))
    out = interpolate(frag, faces, torch.eye(3, dtype=torch.float64))
    assert torch.allclose(out, frag.bary)


def test_packed_meshes_equal_separate_renders():
    v1, f1 = _cuboid("cpu")
    v2, f2 = _sphere("cpu")
    packed = pack_meshes([(v1, f1), (v2, f2)])
    mesh_index = torch.tensor([1, 0, 1])
    c = _camera(3, "cpu")
    feats = [torch.randn(v1.shape[0], 4, dtype=torch.float64), torch.randn(v2.shape[0], 4, dtype=torch.float64)]
    out, mask = render_features(
        packed.vertices,
        packed.faces,
        packed.pack_attributes(feats),
        c,
        (32, 42),
        face_range=packed.face_range(mesh_index),
    )
    for b, m in enumerate(mesh_index.tolist()):
        v, f = ((v1, f1), (v2, f2))[m]
        single, single_mask = render_features(v, f, feats[m], c[b], (32, 42))
        assert torch.equal(mask[b], single_mask[0])
        assert torch.allclose(out[b], single[0])


def test_render_features_shapes_and_errors():
    verts, faces = _cuboid("cpu", torch.float32)
    c = _camera(2, "cpu", torch.float32)
    feats = torch.randn(verts.shape[0], 128)
    out, mask = render_features(verts, faces, feats, c, (32, 42))
    assert out.shape == (2, 128, 32, 42) and mask.shape == (2, 32, 42) and mask.dtype == torch.bool
    assert out.is_contiguous() and (out.permute(0, 2, 3, 1)[~mask] == 0).all()
    # float32 at NeMo's width: the numba kernels equal the torch path (up to summation order)
    frag = rasterize_mesh(verts, faces, c, (32, 42))
    slow = interpolate_channels_first(frag, faces, feats, backend="torch")
    assert torch.allclose(out, slow, atol=1e-5)
    with pytest.raises(ValueError, match=r"points_pix of shape \(B, V, 3\)"):
        rasterize(torch.zeros(5, 3), faces, (4, 4))
    with pytest.raises(ValueError, match="int64"):
        rasterize(torch.zeros(1, 5, 3), faces.int(), (4, 4))
    with pytest.raises(ValueError, match="backend"):
        rasterize(torch.zeros(1, 5, 3), faces[:1] % 5, (4, 4), backend="opengl")


def test_interpolation_refuses_attributes_on_another_device():
    verts, faces = _cuboid("cpu")
    frag = rasterize(_camera(1, "cpu").to_pixels(verts), faces, (8, 8))
    with pytest.raises(ValueError, match="vertex attributes are on meta"):
        interpolate_channels_first(frag, faces, torch.zeros(verts.shape[0], 4, device="meta"))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_render_on_cuda_with_cpu_faces_and_face_ranges_matches_cpu():
    # users pass a mesh's faces and packed face ranges from wherever they were built
    verts, faces = _cuboid("cpu")
    feats = torch.randn(verts.shape[0], 8, dtype=torch.float64)
    c = _camera(2, "cpu")
    fr = torch.tensor([[0, faces.shape[0]], [0, faces.shape[0] // 2]])
    out, mask = render_features(verts, faces, feats, c, (32, 42), face_range=fr)
    pts = c.to("cuda").to_pixels(verts.cuda())
    frag = rasterize(pts, faces, (32, 42), face_range=fr)
    gpu = interpolate_channels_first(frag, faces, feats.cuda())
    assert torch.equal(frag.mask.cpu(), mask) and torch.allclose(gpu.cpu(), out)


# ---- visibility -----------------------------------------------------------------------------


def test_vertex_visibility_cube_faces():
    m = cuboid_mesh(torch.tensor([-0.5, -0.5, -0.5]), torch.tensor([0.5, 0.5, 0.5]), target_vertices=200)
    # camera on CAD -Y (azimuth 0, elevation 0): the -Y face is seen, the +Y face is not
    c = PascalCamera(
        torch.zeros(1), torch.zeros(1), torch.zeros(1), torch.full((1,), 5.0), torch.tensor([[32.0, 32.0]]), 1.0, 200.0
    )
    vis = vertex_visibility(m.vertices, m.faces, c, (64, 64))[0]
    x, y, z = m.vertices.unbind(-1)
    front = (y < -0.49) & (x.abs() < 0.51) & (z.abs() < 0.51)
    assert vis[front].all()  # including the vertices on the silhouette
    assert not vis[y > 0.49].any()
    assert not vis[(y > -0.45) & (y < 0.45) & (x.abs() < 0.49) & (z.abs() < 0.49)].any()


def test_vertex_visibility_occluded_by_another_object():
    front = cuboid_mesh(torch.tensor([-1.0, -2.0, -1.0]), torch.tensor([1.0, -1.8, 1.0]), target_vertices=100)
    back = cuboid_mesh(torch.tensor([-0.2, -0.2, -0.2]), torch.tensor([0.2, 0.2, 0.2]), target_vertices=100)
    packed = pack_meshes([back, front])
    c = PascalCamera(
        torch.zeros(1), torch.zeros(1), torch.zeros(1), torch.full((1,), 5.0), torch.tensor([[32.0, 32.0]]), 1.0, 200.0
    )
    vis = vertex_visibility(packed.vertices, packed.faces, c, (64, 64))[0]
    assert not vis[: back.num_vertices].any()  # the small box is hidden behind the big plate
    assert vis[back.num_vertices :].any()


def test_vertices_outside_image_are_not_visible():
    m = cuboid_mesh(torch.tensor([-0.5, -0.5, -0.5]), torch.tensor([0.5, 0.5, 0.5]), target_vertices=200)
    c = PascalCamera(
        torch.zeros(1), torch.zeros(1), torch.zeros(1), torch.full((1,), 5.0), torch.tensor([[0.0, 32.0]]), 1.0, 200.0
    )
    vis = vertex_visibility(m.vertices, m.faces, c, (64, 64))[0]
    assert not vis[m.vertices[:, 0] < -0.1].any()
    assert vis[m.vertices[:, 0] > 0.1].any()


@pytest.mark.parametrize("batch", [1, 3])
def test_numba_interpolation_independent_of_thread_count(batch):
    # the kernels split work by thread count (pixel chunks at B = 1, slots of images at
    # B = 3); results must not depend on it, and the output is contiguous channels-first.
    # The kernels take torch's thread count (render/threads.py).
    verts, faces = _cuboid("cpu")
    pts = _camera(batch, "cpu").to_pixels(verts)
    g = torch.Generator().manual_seed(2)
    feats = torch.randn(verts.shape[0], 8, generator=g, dtype=torch.float64)
    per_image = torch.randn(batch, verts.shape[0], 3, generator=g, dtype=torch.float64)
    up = torch.randn(batch, 8, 32, 42, generator=g, dtype=torch.float64)
    up2 = torch.randn(batch, 3, 32, 42, generator=g, dtype=torch.float64)
    before = torch.get_num_threads()
    results = []
    try:
        for threads in sorted({1, 2, before}):
            torch.set_num_threads(threads)
            p = pts.detach().clone().requires_grad_(True)
            f, q = feats.clone().requires_grad_(True), per_image.clone().requires_grad_(True)
            frag = rasterize(p, faces, (32, 42), backend="numba")
            a = interpolate_channels_first(frag, faces, f, backend="numba")
            b = interpolate_channels_first(frag, faces, q, backend="numba")
            assert a.is_contiguous() and a.shape == (batch, 8, 32, 42)
            results.append((a, b, *torch.autograd.grad((a * up).sum() + (b * up2).sum(), [p, f, q])))
    finally:
        torch.set_num_threads(before)
    for x, y in zip(results[0], results[-1]):
        assert torch.allclose(x, y, rtol=1e-12, atol=1e-12)
    # and equal to the torch path
    p = pts.detach().clone().requires_grad_(True)
    f, q = feats.clone().requires_grad_(True), per_image.clone().requires_grad_(True)
    frag = rasterize(p, faces, (32, 42), backend="torch")
    a = interpolate_channels_first(frag, faces, f, backend="torch")
    b = interpolate_channels_first(frag, faces, q, backend="torch")
    expected = (a, b, *torch.autograd.grad((a * up).sum() + (b * up2).sum(), [p, f, q]))
    for x, y in zip(results[0], expected):
        assert torch.allclose(x, y, atol=1e-9)


def test_kernels_keep_to_torchs_thread_count_and_leave_it_unchanged():
    """OMP_NUM_THREADS=1 (what torchrun sets per process) limits the numba kernels too,
    and starting numba's OpenMP pool does not raise torch's own count behind its back."""
    import subprocess
    import sys
    import textwrap

    script = textwrap.dedent(
        """
        import numba, torch
        from nemopose.geometry import PascalCamera
        from nemopose.mesh import cuboid_mesh
        from nemopose.render import interpolate_channels_first, rasterize
        assert torch.get_num_threads() == 1
        mesh = cuboid_mesh(torch.tensor([-0.3, -0.6, -0.2]), torch.tensor([0.3, 0.6, 0.2]), target_vertices=100)
        verts, faces = mesh.vertices.to(torch.float64), mesh.faces
        camera = PascalCamera(*(torch.tensor([v], dtype=torch.float64) for v in (0.5, 0.2, 0.1, 4.0)),
                              torch.tensor([16.0, 16.0], dtype=torch.float64), 1.0, 32.0)
        pts = camera.to_pixels(verts).requires_grad_(True)
        frag = rasterize(pts, faces, (32, 32), backend="numba")
        values = torch.randn(verts.shape[0], 4, dtype=torch.float64)
        out = interpolate_channels_first(frag, faces, values, backend="numba")
        out.sum().backward()
        print(torch.get_num_threads(), numba.get_num_threads(), numba.config.NUMBA_NUM_THREADS)
        """
    )
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    env.pop("NUMBA_NUM_THREADS", None)
    done = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    torch_count, numba_count, pool = map(int, done.stdout.split())
    assert (torch_count, numba_count) == (1, 1) and pool >= 1
