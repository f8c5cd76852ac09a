"""The render-and-compare objective: the fused kernel against the torch path, the dense
formula, the grid scoring, a hand-counted case, and finite differences."""

import math

import pytest
import torch
import torch.nn.functional as F

from nemopose.geometry import PascalCamera
from nemopose.mesh import cuboid_mesh
from nemopose.pose import init_poses
from nemopose.pose.grid_scoring import GridScorer
from nemopose.pose.objective import MeshSet, covered_sum, dense_loss, image_scores, loss_from_sum, score_maps
from nemopose.render import render_features

H, W = 16, 42  # feature map


def _meshes():
    a = cuboid_mesh(torch.tensor([-0.25, -0.55, -0.2]), torch.tensor([0.25, 0.55, 0.2]), target_vertices=200)
    b = cuboid_mesh(torch.tensor([-0.3, -0.4, -0.25]), torch.tensor([0.3, 0.45, 0.2]), target_vertices=120)
    return [a, b]


def _camera(B, seed, dtype=torch.float64, requires_grad=False):
    g = torch.Generator().manual_seed(seed)
    values = dict(
        azimuth=torch.rand(B, generator=g, dtype=dtype) * 2 * math.pi,
        elevation=(torch.rand(B, generator=g, dtype=dtype) - 0.3) * 1.0,
        theta=(torch.rand(B, generator=g, dtype=dtype) - 0.5) * 0.6,
        distance=4.5 + torch.rand(B, generator=g, dtype=dtype),
        principal=torch.tensor([[336.0, 128.0]], dtype=dtype).repeat(B, 1)
        + torch.randn(B, 2, generator=g, dtype=dtype) * 8,
    )
    if requires_grad:
        values = {k: v.requires_grad_(True) for k, v in values.items()}
    # crop 256 x 672 at stride 16 -> 16 x 42 feature cells
    return values, PascalCamera(**values).scaled(1 / 16)


def _problem(seed=0, D=16, B=4, clutter_k=2):
    g = torch.Generator().manual_seed(seed)
    meshes = _meshes()
    banks = [F.normalize(torch.randn(m.num_vertices, D, generator=g), dim=1) for m in meshes]
    clutter = F.normalize(torch.randn(clutter_k, D, generator=g), dim=1)
    features = F.normalize(torch.randn(B, D, H, W, generator=g), dim=1)
    mesh_index = torch.arange(B) % 2
    return meshes, banks, clutter, features, mesh_index


@pytest.mark.parametrize("use_clutter", [True, False])
def test_fast_paths_equal_the_dense_formula(use_clutter):
    meshes, banks, clutter, features, mesh_index = _problem()
    clutter = clutter if use_clutter else None
    mesh_set = MeshSet.from_meshes(meshes, dtype=torch.float64)
    B = features.shape[0]
    scores = image_scores(features, banks, clutter, torch.arange(B), mesh_index, mesh_set.max_vertices)
    _, camera = _camera(B, seed=1)
    rows = torch.arange(B)
    expected = torch.cat(
        [
            dense_loss(
                features[b : b + 1].double(),
                meshes[m].vertices.double(),
                meshes[m].faces,
                banks[m].double(),
                None if clutter is None else clutter.double(),
                camera[b],
            )
            for b, m in enumerate(mesh_index.tolist())
        ]
    )
    for backend in ("numba", "torch"):
        S = covered_sum(camera, mesh_set, mesh_index, scores, rows, backend=backend, want_grad=False)
        assert torch.allclose(loss_from_sum(S, scores, rows), expected, atol=1e-6), backend
        covered, s_obj, total = score_maps(camera, mesh_set, mesh_index, scores, rows, backend=backend)
        assert torch.allclose(total, S.to(total), atol=1e-9)
        assert covered.any() and (s_obj[~covered] == 0).all()


@pytest.mark.parametrize("use_clutter", [True, False])
def test_every_implementation_of_the_objective_agrees(use_clutter):
    # The places objective.py's docstring says change together for a new loss, on one
    # random case at the initial grid's own poses: the torch form (covered_sum and
    # score_maps, backend "torch"), the numba kernels (objective and grid), the dense
    # oracle, and the grid scoring of both backends, one element at a whole-cell shift
    # (translation's canvas windows). Changing one of them without the others fails here.
    meshes, banks, clutter, features, _ = _problem(seed=11, B=3)
    clutter = clutter if use_clutter else None
    mesh_index = torch.tensor([0, 1, 0])
    mesh_set = MeshSet.from_meshes(meshes, dtype=torch.float64)
    B, stride = 3, 16
    scores = image_scores(features, banks, clutter, torch.arange(B), mesh_index, mesh_set.max_vertices)
    poses = init_poses(36)
    G, distance = poses.shape[0], 5.0
    principal = torch.tensor([[336.0, 128.0], [320.0, 136.0], [350.0, 120.0]], dtype=torch.float64)
    viewport = torch.full((B,), 3000.0, dtype=torch.float64)
    shift = torch.tensor([[0.0, 0.0], [2.0, -1.0], [-3.0, 2.0]], dtype=torch.float64)  # feature cells
    grid = {}
    for backend in ("numba", "torch"):
        scorer = GridScorer(poses, distance, mesh_set, znear=1e-3, backend=backend, device="cpu")
        grid[backend] = scorer.losses(scores, mesh_index, principal, viewport, stride, shift)  # (B, G)
    # the same poses as cameras: element b at pose g, row b * G + g, the principal point shifted
    camera = PascalCamera(
        poses[:, 0].repeat(B),
        poses[:, 1].repeat(B),
        poses[:, 2].repeat(B),
        torch.full((B * G,), distance, dtype=torch.float64),
        (principal + shift * stride).repeat_interleave(G, 0),
        1.0,
        viewport.repeat_interleave(G),
    ).scaled(1 / stride)
    rows, meshes_of_rows = torch.arange(B).repeat_interleave(G), mesh_index.repeat_interleave(G)
    oracle = torch.cat(
        [
            dense_loss(
                features[b : b + 1].double().expand(G, -1, -1, -1),
                meshes[m].vertices.double(),
                meshes[m].faces,
                banks[m].double(),
                None if clutter is None else clutter.double(),
                camera[b * G : (b + 1) * G],
            )
            for b, m in enumerate(mesh_index.tolist())
        ]
    ).reshape(B, G)
    assert (oracle.amax(1) - oracle.amin(1) > 0.01).all()  # the poses differ in loss
    for backend in ("numba", "torch"):
        S = covered_sum(camera, mesh_set, meshes_of_rows, scores, rows, backend=backend, want_grad=False)
        assert torch.allclose(loss_from_sum(S, scores, rows).reshape(B, G), oracle, atol=1e-6), backend
        _, _, total = score_maps(camera, mesh_set, meshes_of_rows, scores, rows, backend=backend)
        assert torch.allclose(loss_from_sum(total, scores, rows).reshape(B, G), oracle, atol=1e-6), backend
        # the grid's fragments hold float32 barycentrics
        assert torch.allclose(grid[backend], oracle, atol=1e-5), (backend, (grid[backend] - oracle).abs().max())


def test_hand_counted_loss_and_occluder_pixels():
    # every vertex carries e1, so the rendered feature is e1 wherever the mesh covers;
    # features are e1 on the left half of the map and e2 on the right; clutter is e2.
    mesh = _meshes()[0]
    D = 4
    e1, e2 = torch.eye(D)[0], torch.eye(D)[1]
    bank = e1.expand(mesh.num_vertices, D).clone()
    features = torch.zeros(1, D, H, W)
    features[0, 0, :, : W // 2] = 1.0
    features[0, 1, :, W // 2 :] = 1.0
    _, camera = _camera(1, seed=3)
    _, mask = render_features(mesh.vertices.double(), mesh.faces, bank.double(), camera, (H, W))
    mask = mask[0]
    left = torch.zeros(H, W, dtype=torch.bool)
    left[:, : W // 2] = True
    # max(s_obj, s_clu) is 1 except on uncovered left pixels (0); s_clu is 1 on the right half
    expected = 1 - (H * W - (~mask & left).sum().item()) / (H * W) + 0.5
    mesh_set = MeshSet.from_meshes([mesh], dtype=torch.float64)
    zero = torch.zeros(1, dtype=torch.int64)
    scores = image_scores(features, [bank], e2[None], zero, zero, mesh_set.max_vertices)
    covered, s_obj, S = score_maps(camera, mesh_set, zero, scores, zero)
    assert loss_from_sum(S, scores, zero).item() == pytest.approx(expected, abs=1e-6)
    assert torch.equal(covered[0], mask)
    # clutter wins exactly on the covered right-half pixels
    occluder = covered[0] & (scores.s_clu.reshape(H, W) > s_obj[0])
    assert torch.equal(occluder, mask & ~left)
    # without clutter: 1 - (number of covered left pixels) / N
    scores = image_scores(features, [bank], None, zero, zero, mesh_set.max_vertices)
    S = covered_sum(camera, mesh_set, zero, scores, zero, want_grad=False)
    assert loss_from_sum(S, scores, zero).item() == pytest.approx(1 - (mask & left).sum().item() / (H * W), abs=1e-6)


@pytest.mark.parametrize("use_clutter", [True, False])
def test_kernel_gradient_equals_autograd_of_the_torch_path(use_clutter):
    meshes, banks, clutter, features, mesh_index = _problem(seed=5)
    mesh_set = MeshSet.from_meshes(meshes, dtype=torch.float64)
    B = features.shape[0]
    scores = image_scores(
        features, banks, clutter if use_clutter else None, torch.arange(B), mesh_index, mesh_set.max_vertices
    )
    weights = torch.tensor([1.0, -2.0, 0.5, 3.0], dtype=torch.float64)
    grads = {}
    for backend in ("numba", "torch"):
        values, camera = _camera(B, seed=6, requires_grad=True)
        S = covered_sum(camera, mesh_set, mesh_index, scores, torch.arange(B), backend=backend)
        (S * weights).sum().backward()
        grads[backend] = torch.cat([values[k].grad.reshape(B, -1) for k in sorted(values)], 1)
    assert grads["torch"].abs().max() > 0
    assert torch.allclose(grads["numba"], grads["torch"], atol=1e-10, rtol=1e-7)


def test_gradient_matches_central_differences():
    meshes, banks, clutter, features, mesh_index = _problem(seed=7, B=2)
    # a smooth feature map, so that the loss is smooth at the scale of the steps
    features = F.normalize(F.avg_pool2d(features, 5, stride=1, padding=2, count_include_pad=False), dim=1)
    mesh_set = MeshSet.from_meshes(meshes, dtype=torch.float64)
    scores = image_scores(features, banks, clutter, torch.arange(2), mesh_index, mesh_set.max_vertices)
    rows = torch.arange(2)
    values, camera = _camera(2, seed=8, requires_grad=True)
    covered_sum(camera, mesh_set, mesh_index, scores, rows).sum().backward()
    for name in ("azimuth", "elevation", "theta", "distance"):
        eps = 1e-6
        plus = {k: v.detach().clone() for k, v in values.items()}
        minus = {k: v.detach().clone() for k, v in values.items()}
        plus[name] += eps
        minus[name] -= eps
        f = lambda vals: covered_sum(
            PascalCamera(**vals).scaled(1 / 16), mesh_set, mesh_index, scores, rows, want_grad=False
        )
        numeric = (f(plus) - f(minus)) / (2 * eps)
        assert torch.allclose(values[name].grad, numeric, rtol=1e-4, atol=1e-6), name


def test_elements_are_independent_and_rows_are_shared():
    meshes, banks, clutter, features, mesh_index = _problem(seed=9)
    mesh_set = MeshSet.from_meshes(meshes, dtype=torch.float64)
    B = features.shape[0]
    scores = image_scores(features, banks, clutter, torch.arange(B), mesh_index, mesh_set.max_vertices)
    _, camera = _camera(B, seed=10)
    together = covered_sum(camera, mesh_set, mesh_index, scores, torch.arange(B), want_grad=False)
    for b in range(B):
        alone = covered_sum(camera[b], mesh_set, mesh_index[b : b + 1], scores, torch.tensor([b]), want_grad=False)
        assert alone.item() == together[b].item()
    # several poses may read the same similarity row (loss landscapes)
    same = covered_sum(
        camera, mesh_set, torch.zeros(B, dtype=torch.int64), scores, torch.zeros(B, dtype=torch.int64), want_grad=False
    )
    first = covered_sum(
        camera[0],
        mesh_set,
        torch.zeros(1, dtype=torch.int64),
        scores,
        torch.zeros(1, dtype=torch.int64),
        want_grad=False,
    )
    assert same[0].item() == first.item()


def test_backward_without_gradient_request_fails_clearly():
    meshes, banks, clutter, features, mesh_index = _problem(B=1)
    mesh_set = MeshSet.from_meshes(meshes, dtype=torch.float64)
    scores = image_scores(features, banks, clutter, torch.arange(1), mesh_index[:1], mesh_set.max_vertices)
    values, camera = _camera(1, seed=2, requires_grad=True)
    S = covered_sum(camera, mesh_set, mesh_index[:1], scores, torch.arange(1), backend="numba", want_grad=False)
    with pytest.raises(RuntimeError, match="want_grad=False"):
        S.sum().backward()


def test_torch_path_on_each_device_takes_cpu_index_tensors(device):
    # the public API on a GPU: features, meshes and camera there, the index tensors
    # made on the CPU (torch.arange without a device)
    meshes, banks, clutter, features, mesh_index = _problem(seed=5)
    B = features.shape[0]
    rows = torch.arange(B)
    _, camera = _camera(B, seed=6)
    want_scores = image_scores(features, banks, clutter, rows, mesh_index, MeshSet.from_meshes(meshes).max_vertices)
    want = covered_sum(
        camera, MeshSet.from_meshes(meshes, dtype=torch.float64), mesh_index, want_scores, rows, backend="numba"
    )
    mesh_set = MeshSet.from_meshes(meshes, dtype=torch.float64, device=device)
    scores = image_scores(
        features.to(device), [b.to(device) for b in banks], clutter.to(device), rows, mesh_index, mesh_set.max_vertices
    )
    got = covered_sum(camera.to(device), mesh_set, mesh_index, scores, rows, backend="torch")
    assert torch.allclose(got.cpu(), want, atol=1e-5)
    covered, _, total = score_maps(camera.to(device), mesh_set, mesh_index, scores, rows, backend="torch")
    assert covered.any() and torch.allclose(total.cpu(), want, atol=1e-5)


def test_the_numba_backend_names_the_tensors_off_the_cpu():
    meshes, banks, clutter, features, mesh_index = _problem(seed=5)
    mesh_set = MeshSet.from_meshes(meshes, dtype=torch.float64, device="meta")
    scores = image_scores(features, banks, clutter, torch.arange(4), mesh_index, mesh_set.max_vertices)
    _, camera = _camera(4, seed=6)
    with pytest.raises(ValueError, match="numba objective backend needs CPU tensors .*meshes on meta"):
        covered_sum(camera, mesh_set, mesh_index, scores, torch.arange(4), backend="numba")


def test_a_clutter_model_per_mesh_scores_each_element_with_its_meshes():
    from nemopose.pose.objective import clutter_score, image_scores

    gen = torch.Generator().manual_seed(0)
    features = torch.nn.functional.normalize(torch.randn(2, 8, 3, 4, generator=gen), dim=1)
    banks = [torch.nn.functional.normalize(torch.randn(5, 8, generator=gen), dim=1) for _ in range(3)]
    clutter = torch.nn.functional.normalize(torch.randn(3, 2, 8, generator=gen), dim=-1)  # (M, K, D)
    image, mesh = torch.tensor([0, 1, 1, 0]), torch.tensor([2, 0, 1, 1])
    scores = image_scores(features, banks, clutter, image, mesh, 5)
    for e in range(4):
        want = clutter_score(features[image[e]][None], clutter[mesh[e]])[0]
        torch.testing.assert_close(scores.s_clu[e], want)
    shared = image_scores(features, banks, clutter[1], image, mesh, 5)  # one model for all: as before
    torch.testing.assert_close(shared.s_clu, clutter_score(features, clutter[1])[image])
