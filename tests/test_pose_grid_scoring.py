"""Scoring the initial-pose grid (``nemopose.pose.grid_scoring``): windows of one
rendering on a larger canvas, and the torch path against the numba kernel.

The scenes (feature maps rendered from a known pose) are those of test_pose_solver.py."""

from dataclasses import replace

import pytest
import torch

from nemopose.pose import PoseConfig, PoseSolver
from nemopose.pose.grid_scoring import window_pixels
from nemopose.pose.objective import image_scores
from test_pose_solver import CLUTTER, CROP, PRINCIPAL, STRIDE, _bank, _mesh, _scene


def test_initial_poses_at_a_whole_cell_shift_equal_a_rendering_at_the_shifted_principal_point():
    # translation scores the initial poses at each image's own start shift; they are cut
    # from one rendering on a larger canvas, which must equal rendering them again there
    mesh = _mesh(n=150)
    solver = PoseSolver([mesh], [_bank(mesh, 51)], CLUTTER, PoseConfig(init_samples=36), category="car")
    size = (CROP[0] // STRIDE, CROP[1] // STRIDE)
    pad = solver.shift_range(size)
    assert pad == size == (16, 42)
    canvas = solver.grid_scorer.fragments(0, size, PRINCIPAL, 3000.0, STRIDE, pad)
    shifts = [(0, 0), (3, -2), (-30, 10), (30, -9), (-7, 5)]  # beyond half the map too
    pixels, on = window_pixels(canvas, size, pad, torch.tensor(shifts))  # every window at once
    for (dx, dy), pix, keep in zip(shifts, pixels, on):
        want = solver.grid_scorer.fragments(0, size, PRINCIPAL + torch.tensor([dx, dy]) * STRIDE, 3000.0, STRIDE)
        assert want.pix.numel() > 500
        # the canvas keeps its (pixel, pose) order, so the window's fragments come in the rendering's order
        assert torch.equal(pix[keep], want.pix) and torch.equal(canvas.pose_index[keep], want.pose_index), (dx, dy)
        assert torch.equal(canvas.corners[keep], want.corners)
        assert torch.allclose(canvas.bary[keep], want.bary, atol=1e-5)


@pytest.mark.parametrize("clutter", [True, False])
def test_grid_scores_of_the_torch_path_equal_the_numba_kernel_at_every_shift(clutter, monkeypatch):
    # the initial-pose sums straight from both implementations, at shifts up to the
    # canvas's edge in each direction, a repeated one, and without translation
    mesh = _mesh(n=150)
    bank = _bank(mesh, 61)
    config = PoseConfig(init_samples=36, clutter=clutter)
    solvers = {
        b: PoseSolver([mesh], [bank], CLUTTER, replace(config, backend=b), category="car") for b in ("numba", "torch")
    }
    features = _scene(mesh, bank, [0.3, 2.0, 4.0], [0.2, 0.0, 0.4], [0.0, 0.1, -0.1], [5.0, 5.5, 4.5], seed=8)[0]
    solver = solvers["numba"]
    size = tuple(features.shape[-2:])
    ph, pw = solver.shift_range(size)
    rows = torch.tensor([0, 1, 2, 2, 1, 0])
    shifts = torch.tensor([[0, 0], [pw, ph], [-pw, -ph], [pw, -ph], [-pw, ph], [3, -2]])
    scores = image_scores(
        features,
        solver.banks,
        solver.clutter,
        torch.arange(3),
        torch.zeros(3, dtype=torch.long),
        solver.mesh_set.max_vertices,
    )
    for pad, shift in (((ph, pw), shifts), ((0, 0), torch.zeros_like(shifts))):
        canvas = solver.grid_scorer.fragments(0, size, PRINCIPAL.tolist(), 3000.0, STRIDE, pad)
        want = solvers["numba"].grid_scorer.sums(scores, rows, canvas, pad, shift)
        got = solvers["torch"].grid_scorer.sums(scores, rows, canvas, pad, shift)
        assert want.abs().max() > 1.0
        assert torch.allclose(got, want, rtol=1e-5, atol=1e-4), (pad, (got - want).abs().max())
        # in chunks of one element each, the same numbers
        with monkeypatch.context() as patch:
            patch.setattr("nemopose.pose.grid_scoring._GATHER_BUDGET", 1)
            assert torch.equal(solvers["torch"].grid_scorer.sums(scores, rows, canvas, pad, shift), got)
