"""The batched pose solver on feature maps rendered from a known pose."""

import math

import pytest
import torch
import torch.nn.functional as F

from nemopose.geometry import PascalCamera, camera_position, pose_to_rotation, rotation_error
from nemopose.mesh import cuboid_mesh
from nemopose.pose import INIT_GRIDS, PoseConfig, PoseSolver, SolverInputError, adam_update, init_poses
from nemopose.pose.solver import pose_from_camera_position
from nemopose.render import render_features

CROP = (256, 672)
STRIDE = 16  # 16 x 42 feature cells
PRINCIPAL = torch.tensor([336.0, 128.0])
D = 32


def _mesh(lo=(-0.25, -0.55, -0.2), hi=(0.25, 0.55, 0.2), n=250):
    return cuboid_mesh(torch.tensor(lo), torch.tensor(hi), target_vertices=n)


def _bank(mesh, seed):
    g = torch.Generator().manual_seed(seed)
    return F.normalize(torch.randn(mesh.num_vertices, D, generator=g), dim=1)


CLUTTER = F.normalize(torch.randn(1, D, generator=torch.Generator().manual_seed(99)), dim=1)


def _scene(mesh, bank, azimuth, elevation, theta, distance, *, principal=PRINCIPAL, occlude=0.0, seed=0):
    """Feature maps: the normalised rendering of ``bank`` at the pose, cluttered background
    (the clutter direction plus noise); a block of ``occlude`` of the object's cells (its
    right part) replaced by the clutter vector. Returns features and the replaced cells."""
    g = torch.Generator().manual_seed(seed)
    f64 = lambda x: torch.as_tensor(x, dtype=torch.float64)  # noqa: E731
    camera = PascalCamera(f64(azimuth), f64(elevation), f64(theta), f64(distance), f64(principal))
    h, w = CROP[0] // STRIDE, CROP[1] // STRIDE
    rendered, mask = render_features(
        mesh.vertices.double(), mesh.faces, bank.double(), camera.scaled(1 / STRIDE), (h, w)
    )
    B = mask.shape[0]
    noise = torch.randn(B, D, h, w, generator=g, dtype=torch.float64)
    background = F.normalize(1.5 * CLUTTER[0, :, None, None].double() + 0.6 * noise, dim=1)
    features = torch.where(mask[:, None], F.normalize(rendered, dim=1), background)
    replaced = torch.zeros_like(mask)
    if occlude:
        for b in range(B):
            cols = mask[b].any(0).nonzero().squeeze(1)
            # the rightmost columns holding `occlude` of the object's cells
            per_col = mask[b].sum(0).flip(0).cumsum(0).flip(0)  # cells right of (and in) each column
            start = int(cols[(per_col[cols] <= occlude * mask[b].sum()).nonzero().min()])
            replaced[b, :, start:] = mask[b, :, start:]
        features = torch.where(replaced[:, None], CLUTTER[0, :, None, None].double(), features)
    return features.float(), mask, replaced


def _errors_deg(result, azimuth, elevation, theta):
    f64 = lambda x: torch.as_tensor(x, dtype=torch.float64)  # noqa: E731
    R_pred = pose_to_rotation(result.azimuth, result.elevation, result.theta)
    return rotation_error(R_pred, pose_to_rotation(f64(azimuth), f64(elevation), f64(theta))) * 180 / math.pi


def _iou(a, b):
    return ((a & b).sum() / (a | b).sum().clamp(min=1)).item()


POSES = dict(
    azimuth=[0.4, 2.1, 3.6, 5.5],
    elevation=[0.25, 0.05, 0.45, -0.15],
    theta=[0.07, -0.12, 0.2, 0.0],
    distance=[5.0, 5.4, 4.7, 5.2],
)


def test_camera_position_round_trip():
    a = torch.tensor([0.0, 0.5, 2.0, 3.5, 6.0], dtype=torch.float64)
    e = torch.tensor([-0.5, 0.0, 0.3, 1.2, -1.0], dtype=torch.float64)
    d = torch.tensor([5.0, 1.0, 3.3, 7.0, 2.5], dtype=torch.float64)
    az, el, dist = pose_from_camera_position(camera_position(a, e, d))
    assert torch.allclose(torch.remainder(az, 2 * math.pi), a, atol=1e-12)
    assert torch.allclose(el, e, atol=1e-12) and torch.allclose(dist, d, atol=1e-12)


def test_init_grids():
    full = init_poses(144)
    assert full.shape == (144, 3)
    deg = torch.round(full * 180 / math.pi).long()
    assert sorted(set(deg[:, 0].tolist())) == list(range(0, 360, 30))
    assert sorted(set(deg[:, 1].tolist())) == [-30, 0, 30, 60]
    assert sorted(set(deg[:, 2].tolist())) == [-30, 0, 30]
    # azimuth-major order: row 37 is azimuth 3 (90 deg), elevation 0 (-30), theta 1 (0)
    assert deg[37].tolist() == [90, -30, 0]
    for n in INIT_GRIDS:
        grid = init_poses(n)
        assert grid.shape == (n, 3)
        assert len(set(map(tuple, grid.tolist()))) == n  # no repeated pose
        assert set(map(tuple, torch.round(grid * 180 / math.pi).tolist())) <= set(map(tuple, deg.tolist()))
    with pytest.raises(ValueError, match="grid size 7"):
        init_poses(7)


def test_start_distance_follows_the_class_and_the_crop_focal():
    # a crop of focal f shows the scale-normalised view (focal 1, distance D) at distance D f
    mesh = _mesh(n=100)
    bank = _bank(mesh, 41)
    features, _, _ = _scene(mesh, bank, **{k: v[:1] for k, v in POSES.items()}, seed=42)
    for category, focal, expected in (
        ("car", 1.0, 5.0),
        ("aeroplane", 1.0, 7.0),
        ("car", 2.0, 10.0),
        ("unknown", 0.5, 2.5),
    ):
        solver = PoseSolver([mesh], [bank], CLUTTER, PoseConfig(steps=0, init_samples=12), category=category)
        result = solver.solve(features, PRINCIPAL, focal, subtype=torch.zeros(1, dtype=torch.long), stride=STRIDE)
        assert result.distance.item() == pytest.approx(expected)
        if focal == 1.0:  # then the start camera is the grid's own: same loss
            assert result.loss.item() == pytest.approx(result.init_loss.item(), abs=1e-9)
    assert PoseConfig(distance=6.0).distance == 6.0


def test_adam_update_matches_torch_adam_per_row():
    # two rows with different learning rates and step counts behave like two torch Adams
    target = torch.tensor([[1.0, -2.0, 0.5], [3.0, 0.0, -1.0]], dtype=torch.float64)
    betas, eps = (0.4, 0.6), 1e-8
    p = torch.zeros(2, 3, dtype=torch.float64)
    m, v = torch.zeros_like(p), torch.zeros_like(p)
    step = torch.tensor([0, 5])
    refs = [torch.zeros(3, dtype=torch.float64, requires_grad=True) for _ in range(2)]
    opts = [
        torch.optim.Adam([refs[0]], lr=0.05, betas=betas, eps=eps),
        torch.optim.Adam([refs[1]], lr=0.01, betas=betas, eps=eps),
    ]
    # row 1 starts 5 steps later in its life: run its torch twin 5 steps first
    for _ in range(5):
        opts[1].zero_grad()
        ((refs[1] - target[1]) ** 2).sum().backward()
        opts[1].step()
    with torch.no_grad():
        p[1] = refs[1]
    m[1] = opts[1].state[refs[1]]["exp_avg"]
    v[1] = opts[1].state[refs[1]]["exp_avg_sq"]
    for _ in range(20):
        grad = 2 * (p - target)
        p = p - adam_update(grad, m, v, step, torch.tensor([0.05, 0.01], dtype=torch.float64), betas, eps)
        step += 1
        for r, opt in zip(range(2), opts):
            opt.zero_grad()
            ((refs[r] - target[r]) ** 2).sum().backward()
            opt.step()
    assert torch.allclose(p, torch.stack([r.detach() for r in refs]), atol=1e-12)


def test_learning_rate_schedule_compounds():
    lr = PoseConfig().lr_at(torch.tensor([0, 99, 100, 199, 200, 299]))
    assert torch.allclose(lr, torch.tensor([0.05, 0.05, 0.01, 0.01, 0.002, 0.002], dtype=torch.float64))


@pytest.mark.parametrize("occlude", [0.0, 0.4])
def test_recovers_known_pose(occlude):
    mesh = _mesh()
    bank = _bank(mesh, 1)
    features, mask, replaced = _scene(mesh, bank, **POSES, occlude=occlude, seed=2)
    solver = PoseSolver([mesh], [bank], CLUTTER, PoseConfig(), category="car")
    result = solver.solve(features, PRINCIPAL, subtype=torch.zeros(4, dtype=torch.long), stride=STRIDE)
    errors = _errors_deg(result, POSES["azimuth"], POSES["elevation"], POSES["theta"])
    assert (errors < 2.0).all(), errors
    assert torch.allclose(result.distance, torch.tensor(POSES["distance"], dtype=torch.float64), rtol=0.02)
    assert (result.loss <= result.init_loss).all()
    for b in range(4):
        assert _iou(result.silhouette[b], mask[b]) > 0.9
        if occlude:
            # the predicted occluder map is the replaced block
            assert _iou(result.occluder[b], replaced[b]) > 0.8, b
            assert replaced[b].sum() >= 0.3 * mask[b].sum()
        else:
            assert result.occluder[b].sum() <= 0.05 * mask[b].sum()


def test_without_clutter_model_recovers_poses_and_reports_no_occluders():
    # the "w/o outlier" objective (1 - mean s_obj): no clutter model, so no occluder map
    mesh = _mesh()
    bank = _bank(mesh, 1)
    features, _, _ = _scene(mesh, bank, **POSES, seed=2)
    solver = PoseSolver([mesh], [bank], None, PoseConfig(clutter=False, steps=60), category="car")
    result = solver.solve(features, PRINCIPAL, subtype=torch.zeros(4, dtype=torch.long), stride=STRIDE)
    assert not result.occluder.any()
    assert (_errors_deg(result, POSES["azimuth"], POSES["elevation"], POSES["theta"]) < 3.0).all()


def test_batching_does_not_couple_images():
    mesh = _mesh(n=150)
    bank = _bank(mesh, 3)
    features, _, _ = _scene(mesh, bank, **POSES, seed=4)
    config = PoseConfig(steps=40, init_samples=12)
    subtype = torch.zeros(4, dtype=torch.long)
    together = PoseSolver([mesh], [bank], CLUTTER, config).solve(features, PRINCIPAL, subtype=subtype, stride=STRIDE)
    solver = PoseSolver([mesh], [bank], CLUTTER, PoseConfig(steps=40, init_samples=12, batch_size=1))
    alone = solver.solve(features, PRINCIPAL, subtype=subtype, stride=STRIDE)
    for name in ("azimuth", "elevation", "theta", "distance", "loss", "init_index"):
        assert torch.allclose(getattr(together, name).double(), getattr(alone, name).double(), atol=1e-9), name
    assert torch.equal(together.occluder, alone.occluder)


@pytest.mark.parametrize("translation", [False, True])
def test_fused_cpu_refinement_equals_the_torch_loop(translation):
    # the CPU runs Adam inside one kernel call; CUDA runs the torch loop with autograd
    mesh = _mesh(n=100)
    bank = _bank(mesh, 31)
    features, _, _ = _scene(mesh, bank, **{k: v[:2] for k, v in POSES.items()}, seed=32)
    results = {}
    for backend in ("numba", "torch"):
        config = PoseConfig(steps=25, init_samples=12, translation=translation, backend=backend)
        solver = PoseSolver([mesh], [bank], CLUTTER, config, category="car")
        results[backend] = solver.solve(features, PRINCIPAL, subtype=torch.zeros(2, dtype=torch.long), stride=STRIDE)
    fused, loop = results["numba"], results["torch"]
    assert not torch.equal(fused.init_loss, fused.loss)  # it moved
    for name in ("azimuth", "elevation", "theta", "distance", "principal", "loss"):
        assert torch.allclose(getattr(fused, name), getattr(loop, name), atol=1e-8), name
    assert torch.equal(fused.init_index, loop.init_index)
    assert torch.equal(fused.occluder, loop.occluder) and torch.equal(fused.silhouette, loop.silhouette)


def test_without_subtype_picks_the_right_mesh():
    long_box = _mesh(n=150)
    tall_box = _mesh(lo=(-0.2, -0.25, -0.35), hi=(0.2, 0.25, 0.35), n=150)
    banks = [_bank(long_box, 5), _bank(tall_box, 6)]
    poses = {k: v[:2] for k, v in POSES.items()}
    f_long, _, _ = _scene(long_box, banks[0], **{k: v[:1] for k, v in poses.items()}, seed=7)
    f_tall, _, _ = _scene(tall_box, banks[1], **{k: v[1:] for k, v in poses.items()}, seed=8)
    solver = PoseSolver([long_box, tall_box], banks, CLUTTER, PoseConfig(steps=100), category="car")
    result = solver.solve(torch.cat([f_long, f_tall]), PRINCIPAL, subtype=None, stride=STRIDE)
    assert result.subtype.tolist() == [0, 1]
    assert not torch.isnan(result.subtype_loss).any()
    assert torch.equal(result.loss, result.subtype_loss.min(1).values)
    assert (_errors_deg(result, poses["azimuth"], poses["elevation"], poses["theta"]) < 2.0).all()


def test_translation_recovers_an_off_centre_object():
    mesh = _mesh(lo=(-0.15, -0.35, -0.12), hi=(0.15, 0.35, 0.12), n=150)
    bank = _bank(mesh, 11)
    true_principal = PRINCIPAL + torch.tensor([56.0, -20.0])
    pose = {k: v[:1] for k, v in POSES.items()}
    features, _, _ = _scene(mesh, bank, **pose, principal=true_principal, seed=12)
    solver = PoseSolver([mesh], [bank], CLUTTER, PoseConfig(translation=True), category="car")
    result = solver.solve(features, PRINCIPAL, subtype=torch.zeros(1, dtype=torch.long), stride=STRIDE)
    assert (_errors_deg(result, pose["azimuth"], pose["elevation"], pose["theta"]) < 3.0).all()
    assert torch.allclose(result.principal[0].float(), true_principal, atol=4.0)


def test_losses_at_is_lowest_at_the_true_pose():
    mesh = _mesh(n=150)
    bank = _bank(mesh, 13)
    features, _, _ = _scene(mesh, bank, [1.0], [0.2], [0.1], [5.0], seed=14)
    solver = PoseSolver([mesh], [bank], CLUTTER, category="car")
    offsets = torch.linspace(-0.6, 0.6, 13, dtype=torch.float64)
    camera = PascalCamera(
        1.0 + offsets, torch.full((13,), 0.2), torch.full((13,), 0.1), torch.full((13,), 5.0), PRINCIPAL
    )
    losses = solver.losses_at(features[0], camera, stride=STRIDE)
    assert losses.shape == (13,) and int(losses.argmin()) == 6


def test_bad_inputs_name_the_field():
    mesh = _mesh(n=100)
    bank = _bank(mesh, 0)
    with pytest.raises(SolverInputError, match="vertex bank 0"):
        PoseSolver([mesh], [bank[:-1]], CLUTTER)
    with pytest.raises(SolverInputError, match="clutter"):
        PoseSolver([mesh], [bank], None)
    with pytest.raises(SolverInputError, match="init_samples"):
        PoseConfig(init_samples=5)
    solver = PoseSolver([mesh], [bank], CLUTTER, PoseConfig(steps=0))
    with pytest.raises(SolverInputError, match="features"):
        solver.solve(torch.zeros(1, D + 1, 16, 42), PRINCIPAL)
    with pytest.raises(SolverInputError, match="subtype"):
        solver.solve(torch.zeros(1, D, 16, 42), PRINCIPAL, subtype=torch.tensor([1]))
    with pytest.raises(SolverInputError, match="principal"):
        solver.solve(torch.zeros(2, D, 16, 42), torch.zeros(3, 2))
    unit = torch.nn.functional.normalize(torch.randn(1, D, 16, 42, generator=torch.Generator().manual_seed(0)), dim=1)
    solver.solve(unit.to(torch.bfloat16).float(), PRINCIPAL)  # bfloat16 rounding is within the tolerance
    for scale in (3.0, 0.2):  # a backbone without its normalisation
        with pytest.raises(SolverInputError, match=r"unit feature vectors.*672 of 672 cells.*normalize"):
            solver.solve(unit * scale, PRINCIPAL)
        with pytest.raises(SolverInputError, match="unit feature vectors"):
            solver.losses_at(
                unit[0] * scale, PascalCamera(*(torch.tensor([v]) for v in (1.0, 0.2, 0.1, 5.0)), PRINCIPAL), stride=8
            )


def test_non_finite_features_banks_or_losses_are_errors_never_predictions(monkeypatch):
    """Issue 28: NaN features (a corrupt model's) once gave pose (0, 0, 0) rows with a NaN
    loss, or a message telling the user to normalise them."""
    import nemopose.pose.solver as solver_module

    mesh = _mesh(n=150)
    bank = _bank(mesh, 3)
    solver = PoseSolver([mesh], [bank], CLUTTER, PoseConfig(steps=2))
    unit = F.normalize(torch.randn(2, D, 16, 42, generator=torch.Generator().manual_seed(0)), dim=1)
    broken = unit.clone()
    broken[1, :, 3, 4] = float("nan")
    with pytest.raises(SolverInputError, match=r"features are not finite: 1 of 1344 cells hold NaN or inf") as info:
        solver.solve(broken, PRINCIPAL)
    assert "normalize" not in str(info.value)
    for banks, clutter, what in (
        ([bank.masked_fill(torch.arange(bank.shape[0])[:, None] == 7, float("nan"))], CLUTTER, "vertex bank 0"),
        ([bank], CLUTTER * float("inf"), "the clutter model"),
    ):
        with pytest.raises(SolverInputError, match=f"{what} holds non-finite values"):
            PoseSolver([mesh], banks, clutter)
    # a loss that comes out NaN however (here: the objective made to give one) is an error too
    real = solver_module.loss_from_sum

    def nan_for_the_second(total, scores, index):
        loss = real(total, scores, index).clone()
        loss[1:] = float("nan")
        return loss

    monkeypatch.setattr(solver_module, "loss_from_sum", nan_for_the_second)
    with pytest.raises(
        SolverInputError, match=r"pose loss is not finite for 1 of 2 hypotheses \(first: image 1, mesh 0\)"
    ):
        solver.solve(unit, PRINCIPAL)


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_a_refinement_step_turns_the_camera_alike_whatever_the_crop_focal(backend):
    # Adam's first step moves every parameter by lr: the camera centre is held as C / f,
    # as in the release's fixed-focal frame, so a crop of a far object (focal 2.5) is
    # refined at the same angular pace as one at focal 1 (with C itself, 2.5 x slower)
    mesh = _mesh(n=150)
    bank = _bank(mesh, 3)
    features, _, _ = _scene(mesh, bank, [1.0], [0.2], [0.1], [5.0], seed=4)
    config = PoseConfig(steps=1, backend=backend)
    solver = PoseSolver([mesh], [bank], CLUTTER, config, category="car")
    for focal in (1.0, 2.5):
        result = solver.solve(features, PRINCIPAL, focal=focal)
        start = solver.grid[result.init_index]  # (1, 3): azimuth, elevation, theta
        before = camera_position(start[:, 0], start[:, 1], torch.tensor([solver.start_distance], dtype=torch.float64))
        after = camera_position(result.azimuth, result.elevation, result.distance / focal)
        torch.testing.assert_close(
            (after - before).abs(), torch.full((1, 3), config.lr, dtype=torch.float64), rtol=1e-3, atol=1e-6
        )
        assert abs(float(result.theta[0] - start[0, 2])) == pytest.approx(config.lr, rel=1e-3)


@pytest.mark.parametrize("translation, clutter, given, focal", [(True, True, False, 1.0), (False, False, True, 2.5)])
def test_the_torch_path_on_each_device_equals_the_cpu_kernels(device, translation, clutter, given, focal):
    # the path CUDA runs (torch backend, float32 there) against the fused CPU kernels:
    # translation, no clutter model, subtype search, a crop focal other than 1 (the
    # refinement's C / f) and losses_at included
    boxes = [_mesh(n=100), _mesh(lo=(-0.2, -0.25, -0.35), hi=(0.2, 0.25, 0.35), n=100)]
    banks = [_bank(boxes[0], 41), _bank(boxes[1], 42)]
    poses = {k: v[:2] for k, v in POSES.items()}
    features = torch.cat(
        [
            _scene(boxes[0], banks[0], **{k: v[:1] for k, v in poses.items()}, seed=43)[0],
            _scene(boxes[1], banks[1], **{k: v[1:] for k, v in poses.items()}, seed=44)[0],
        ]
    )
    subtype = torch.tensor([0, 1]) if given else None
    results, solvers = {}, {}
    for where, backend in (("cpu", "numba"), (device, "torch")):
        config = PoseConfig(steps=30, init_samples=12, translation=translation, clutter=clutter, backend=backend)
        solvers[backend] = PoseSolver(boxes, banks, CLUTTER if clutter else None, config, category="car", device=where)
        results[backend] = solvers[backend].solve(
            features.to(where), PRINCIPAL, focal=focal, subtype=subtype, stride=STRIDE
        )
    fused, loop = results["numba"], results["torch"]
    tol = 1e-8 if device.type == "cpu" else 2e-3  # float64 on the CPU, float32 on CUDA
    assert fused.subtype.tolist() == loop.subtype.tolist() == [0, 1]
    for name in ("azimuth", "elevation", "theta", "distance", "principal", "loss"):
        got, want = getattr(loop, name).double().cpu(), getattr(fused, name).double()
        assert torch.allclose(got, want, atol=tol * (100 if name == "principal" else 1)), (name, got, want)
    assert (_errors_deg(loop, poses["azimuth"], poses["elevation"], poses["theta"]) < 3.0).all()
    silhouettes_agree = (loop.silhouette.cpu() == fused.silhouette).float().mean()
    assert silhouettes_agree >= (1.0 if device.type == "cpu" else 0.99)
    offsets = torch.linspace(-0.6, 0.6, 7, dtype=torch.float64)
    sweep = PascalCamera(
        poses["azimuth"][0] + offsets,
        torch.full((7,), poses["elevation"][0]),
        torch.full((7,), poses["theta"][0]),
        torch.full((7,), poses["distance"][0]),
        PRINCIPAL,
    )
    want = solvers["numba"].losses_at(features[0], sweep, stride=STRIDE)
    got = solvers["torch"].losses_at(features[0].to(device), sweep, stride=STRIDE)
    assert torch.allclose(got.double().cpu(), want.double(), atol=tol) and int(want.argmin()) == 3


def test_translation_finds_an_object_far_from_the_principal_point_it_is_given():
    # the object near the bottom-right corner, the solver told the top-left one: the
    # start shift (about 33 x 10 cells) is more than half the map
    mesh = _mesh(n=150)
    bank = _bank(mesh, 41)
    pose = {k: [v[0], v[2]] for k, v in POSES.items()}
    true_principal = torch.tensor([560.0, 190.0])
    features, _, _ = _scene(mesh, bank, **pose, principal=true_principal, seed=5)
    solver = PoseSolver([mesh], [bank], CLUTTER, PoseConfig(translation=True), category="car")
    result = solver.solve(features, torch.tensor([40.0, 30.0]), subtype=torch.zeros(2, dtype=torch.long), stride=STRIDE)
    assert (_errors_deg(result, pose["azimuth"], pose["elevation"], pose["theta"]) < 3.0).all()
    assert torch.allclose(result.principal.float(), true_principal.expand(2, 2), atol=16.0)
