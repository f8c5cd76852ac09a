"""StarMap: the weighted rigid alignment, the heatmap targets against the peak extraction,
the viewpoint from exact network outputs, a tiny training that learns, and the CLI."""

from __future__ import annotations

import json
import math

import pytest
import torch
from click.testing import CliRunner

from nemopose.baseline.model import InputLayout
from nemopose.baseline.starmap import (
    STRIDE,
    StarMapNet,
    heatmap_peaks,
    keypoint_depths,
    ransac_rigid_alignment,
    starmap_loss,
    starmap_rotation,
    starmap_targets,
    weighted_rigid_alignment,
)
from nemopose.geometry import PascalCamera, pose_to_rotation, rotation_error


def random_rotation(g: torch.Generator) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=g, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r))
    return q if torch.det(q) > 0 else -q


def degrees(R, R_true) -> float:
    return math.degrees(float(rotation_error(R, R_true)))


def test_alignment_recovers_rotation_scale_and_translation_from_exact_points():
    g = torch.Generator().manual_seed(0)
    for _ in range(5):
        R_true, s_true, t_true = (
            random_rotation(g),
            0.5 + torch.rand((), generator=g).item(),
            torch.randn(3, generator=g),
        )
        source = torch.randn(9, 3, generator=g, dtype=torch.float64)
        target = s_true * source @ R_true.T + t_true
        R, s, t = weighted_rigid_alignment(source, target, torch.rand(9, generator=g) + 0.1)
        assert degrees(R, R_true) < 1e-6 and s == pytest.approx(s_true, rel=1e-9)
        assert torch.allclose(t, t_true.double(), atol=1e-9) and torch.det(R) == pytest.approx(1.0)


def test_alignment_never_returns_a_reflection():
    g = torch.Generator().manual_seed(1)
    source = torch.randn(6, 3, generator=g, dtype=torch.float64)
    mirrored = source * torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)  # no rotation maps it exactly
    R, _, _ = weighted_rigid_alignment(source, mirrored, torch.ones(6))
    assert torch.det(R) == pytest.approx(1.0) and torch.allclose(R @ R.T, torch.eye(3, dtype=torch.float64))


def test_alignment_with_outliers_follows_the_weights():
    g = torch.Generator().manual_seed(2)
    R_true = random_rotation(g)
    source = torch.randn(12, 3, generator=g, dtype=torch.float64)
    target = source @ R_true.T
    target[:3] = 3.0 * torch.randn(3, 3, generator=g, dtype=torch.float64)  # three wrong correspondences
    weights = torch.ones(12)
    plain, _, _ = weighted_rigid_alignment(source, target, weights)
    weights[:3] = 1e-3  # the heatmap is unsure of them
    weighted, _, _ = weighted_rigid_alignment(source, target, weights)
    assert degrees(weighted, R_true) < 0.5 < 5.0 < degrees(plain, R_true)
    with pytest.raises(ValueError, match="all zero"):
        weighted_rigid_alignment(source, target, torch.zeros(12))


def test_ransac_alignment_leaves_out_mirrored_correspondences_that_the_weights_trust():
    """Three of ten peaks with full confidence but the canonical x of the other side (a
    left wheel taken for a right one): the weighted alignment is pulled off, RANSAC finds
    the exact transform on the seven right ones and flags exactly the three."""
    g = torch.Generator().manual_seed(3)
    R_true, s_true, t_true = random_rotation(g), 1.3, torch.randn(3, generator=g, dtype=torch.float64)
    canonical = torch.randn(10, 3, generator=g, dtype=torch.float64)
    canonical[:, 0] = canonical[:, 0].abs() + 1.0  # well away from the mirror plane
    target = s_true * canonical @ R_true.T + t_true
    predicted = canonical.clone()
    predicted[[1, 4, 7], 0] *= -1.0
    weights = torch.rand(10, generator=g) + 0.5
    plain, _, _ = weighted_rigid_alignment(predicted, target, weights)
    R, s, t, inliers = ransac_rigid_alignment(predicted, target, weights, inlier_distance=0.05)
    assert degrees(plain, R_true) > 2.0
    assert degrees(R, R_true) < 1e-6 and s == pytest.approx(s_true, rel=1e-9) and torch.allclose(t, t_true)
    assert inliers.tolist() == [i not in (1, 4, 7) for i in range(10)]
    # only the heaviest max_points points propose; the refit still uses every inlier
    R, _, _, inliers = ransac_rigid_alignment(predicted, target, weights, inlier_distance=0.05, max_points=6)
    assert degrees(R, R_true) < 1e-6 and int(inliers.sum()) == 7


def test_ransac_alignment_of_three_points_or_without_a_consensus_is_the_weighted_one():
    g = torch.Generator().manual_seed(4)
    source, target = torch.randn(3, 3, generator=g), torch.randn(3, 3, generator=g)
    weights = torch.tensor([1.0, 2.0, 3.0])
    R, s, t, inliers = ransac_rigid_alignment(source, target, weights, inlier_distance=0.1)
    R0, s0, t0 = weighted_rigid_alignment(source, target, weights)
    assert torch.equal(R, R0) and s == s0 and torch.equal(t, t0) and bool(inliers.all())
    source, target = torch.randn(8, 3, generator=g), torch.randn(8, 3, generator=g)  # unrelated: no 3 agree
    R, _, _, inliers = ransac_rigid_alignment(source, target, torch.ones(8), inlier_distance=1e-9)
    assert torch.equal(R, weighted_rigid_alignment(source, target, torch.ones(8))[0]) and bool(inliers.all())


def test_ransac_alignment_skips_collinear_triples_and_checks_its_arguments():
    g = torch.Generator().manual_seed(5)
    line = torch.linspace(-1, 1, 6, dtype=torch.float64)[:, None] * torch.tensor([[1.0, 2.0, 0.5]], dtype=torch.float64)
    target = line + 0.01 * torch.randn(6, 3, generator=g, dtype=torch.float64)
    # every triple is collinear: nothing proposes, so the result is the plain weighted alignment
    R, _, _, inliers = ransac_rigid_alignment(line, target, torch.ones(6), inlier_distance=1.0)
    assert torch.equal(R, weighted_rigid_alignment(line, target, torch.ones(6))[0]) and bool(inliers.all())
    with pytest.raises(ValueError, match="max_points must be at least 3"):
        ransac_rigid_alignment(line, target, torch.ones(6), inlier_distance=1.0, max_points=2)
    output = torch.zeros(5, 8, 8)
    output[0, 2, 2] = output[0, 5, 5] = output[0, 2, 6] = 1.0
    camera = dict(principal=(16.0, 16.0), focal=1.0, viewport=100.0, distance=5.0)
    with pytest.raises(ValueError, match="alignment must be 'weighted' or 'ransac'"):
        starmap_rotation(output, camera, 1.0, 0.5, alignment="median")


def test_heatmap_targets_and_peak_extraction_agree_on_a_toy_image():
    xy = torch.tensor([[10.3, 9.1], [41.7, 22.6], [26.0, 40.0], [50.0, 5.0]], dtype=torch.float64)
    visible = torch.tensor([True, True, True, False])  # the last one is hidden: no peak, no target
    canonical = torch.arange(12, dtype=torch.float64).reshape(4, 3) / 12
    depth = torch.tensor([0.1, -0.2, 0.3, 0.4], dtype=torch.float64)
    heatmap, features, mask = starmap_targets(xy, visible, canonical, depth, (12, 16), sigma=1.0)
    assert heatmap.shape == (12, 16) and features.shape == (4, 12, 16) and float(heatmap.max()) <= 1.0
    cells, uv, scores = heatmap_peaks(heatmap, threshold=0.5)
    assert len(cells) == 3
    found = (uv.double() + 0.5) * STRIDE  # cell coordinates back to crop pixels
    for point in xy[:3]:  # each visible keypoint is found to a hundredth of a pixel
        assert float((found - point).norm(dim=1).min()) < 1e-2
    # the canonical and depth targets sit on the cells next to each keypoint, each its own
    for k in range(3):
        i, j = (int(round(float(v) / STRIDE - 0.5)) for v in xy[k].flip(0))
        assert mask[i, j] == 1 and torch.allclose(
            features[:, i, j], torch.cat([canonical[k], depth[k : k + 1]]).float()
        )
    assert mask.sum() < 3 * 9 + 1 and features[:, mask == 0].abs().max() == 0
    # too few peaks above the threshold: the best local maxima are taken anyway
    assert len(heatmap_peaks(heatmap, threshold=2.0, min_peaks=3)[0]) == 3
    assert len(heatmap_peaks(torch.zeros(5, 5), threshold=0.1, min_peaks=3)[0]) == 3


def camera_of(az, el, th, principal=(80.0, 32.0), viewport=750.0, distance=5.0):
    t = lambda v: torch.tensor([float(v)], dtype=torch.float64)  # noqa: E731
    return PascalCamera(
        azimuth=t(az),
        elevation=t(el),
        theta=t(th),
        distance=t(distance),
        principal=torch.tensor([principal], dtype=torch.float64),
        focal=t(1.0),
        viewport=t(viewport),
    )


BOX = 0.2 * torch.tensor(
    [[1.2, -2, 0.3], [-1.2, -2, 0.3], [1.2, 2, 0.3], [-1.2, 2, 0.3], [0.8, -1, 1.4], [-0.8, -1, 1.4], [0.8, 1.2, 1.4]],
    dtype=torch.float64,
)


def test_keypoint_depths_are_the_cameras_depth_minus_the_distance():
    pose = (0.7, 0.15, 0.05)
    pix = camera_of(*pose).to_pixels(BOX)[0]
    depth = keypoint_depths(BOX, *(torch.tensor(v, dtype=torch.float64) for v in pose))
    assert torch.allclose(depth, pix[:, 2] - 5.0)


@pytest.mark.parametrize("pose", [(0.7, 0.15, 0.05), (3.5, 0.4, -0.1), (5.9, -0.05, 0.2)])
def test_the_viewpoint_of_exact_outputs_is_the_true_one(pose):
    """Outputs made from the true keypoints (the training targets) give back the pose."""
    pix = camera_of(*pose).to_pixels(BOX)[0]
    depth = keypoint_depths(BOX, *(torch.tensor(v, dtype=torch.float64) for v in pose))
    scale = float(BOX.norm(dim=1).max())
    inside = (pix[:, 0] >= 0) & (pix[:, 0] < 160) & (pix[:, 1] >= 0) & (pix[:, 1] < 64)
    heatmap, features, _ = starmap_targets(pix[:, :2], inside, BOX / scale, depth / scale, (16, 40), sigma=1.0)
    output = torch.cat([heatmap[None], features])
    camera = dict(principal=(80.0, 32.0), focal=1.0, viewport=750.0, distance=5.0)
    R, n = starmap_rotation(output, camera, scale, threshold=0.5)
    assert n == int(inside.sum()) >= 3
    assert degrees(R, pose_to_rotation(*(torch.tensor(v, dtype=torch.float64) for v in pose))) < 0.05
    # the same in a letterboxed input: the peaks are mapped back to the crop
    layout = InputLayout.build({"toy": (64, 160), "other": (128, 128)})
    placed = layout.to_canvas("toy", pix[:, :2])
    size = (layout.canvas[0] // STRIDE, layout.canvas[1] // STRIDE)
    heatmap, features, _ = starmap_targets(placed, inside, BOX / scale, depth / scale, size, sigma=1.0)
    R2, _ = starmap_rotation(
        torch.cat([heatmap[None], features]), camera, scale, 0.5, to_crop=lambda q: layout.from_canvas("toy", q)
    )
    assert degrees(R2, R) < 0.05


def test_training_targets_decode_to_the_pose_and_flipped_ones_to_the_mirrored_pose(tmp_path):
    """StarMapSamples on toy boxes: the targets, read as exact outputs, give the annotated
    rotation; a mirrored sample's (image flipped, canonical x negated) give the rotation of
    the mirrored scene, ``diag(-1, 1, 1) R diag(-1, 1, 1)``, seen with the mirrored principal point."""
    from nemopose.baseline.starmap import canonical_axis_scales, keypoint_scale
    from nemopose.baseline.starmap_train import StarMapSamples
    from nemopose.data import PreparedDataset
    from nemopose.engine.toydata import write_toy_dataset

    write_toy_dataset(tmp_path, num_images=6, crop_size=(64, 96), num_subtypes=2, keypoints=True, fill=0.7)
    ds = PreparedDataset(tmp_path, "box", "train", mesh_type=None, keypoints=True)
    layout = InputLayout.build({"box": ds.image_size})
    scale = keypoint_scale(ds.keypoints)
    plain = StarMapSamples([ds], layout, {"box": scale}, sigma=1.0)
    flipped = StarMapSamples([ds], layout, {"box": scale}, sigma=1.0, flip=True)
    axes = canonical_axis_scales(ds.keypoints)
    assert len(set(axes)) > 1 and max(axes) <= scale  # a box with sides of different lengths
    per_axis = StarMapSamples([ds], layout, {"box": scale}, sigma=1.0, canonical_scales={"box": axes})
    mirror = torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64))
    mirrored_count = 0
    for i in range(len(ds)):
        s = ds[i]
        R_true = pose_to_rotation(*(torch.tensor(s[k], dtype=torch.float64) for k in ("azimuth", "elevation", "theta")))
        camera = {k: s[k].tolist() if hasattr(s[k], "tolist") else s[k] for k in ("principal", "focal", "viewport")}
        camera["distance"] = s["distance"]
        for samples in (plain, flipped):
            t = samples[(0, i)]
            mirrored = not torch.equal(t["image"], s["image"])
            cam = dict(camera, principal=(96 - camera["principal"][0], camera["principal"][1])) if mirrored else camera
            R, _ = starmap_rotation(torch.cat([t["heatmap"][None], t["features"]]), cam, scale, 0.5)
            expected = mirror @ R_true @ mirror if mirrored else R_true
            assert degrees(R, expected) < 1.0, (i, mirrored)
            if mirrored:
                assert torch.equal(t["image"], s["image"].flip(-1))
                mirrored_count += 1
        # per-axis targets: each canonical channel divided by its axis's extent; decoded with
        # the same scales they give the pose, decoded isotropically they do not
        t, t_iso = per_axis[(0, i)], plain[(0, i)]
        on = t["mask"] > 0
        ratio = t["features"][:3, on] / t_iso["features"][:3, on]
        expected_ratio = torch.tensor([scale / a for a in axes], dtype=torch.float32)[:, None].expand_as(ratio)
        assert torch.allclose(
            ratio[t_iso["features"][:3, on].abs() > 1e-3],
            expected_ratio[t_iso["features"][:3, on].abs() > 1e-3],
            rtol=1e-4,
        )
        output = torch.cat([t["heatmap"][None], t["features"]])
        R, _ = starmap_rotation(output, camera, scale, 0.5, canonical_scale=axes)
        assert degrees(R, R_true) < 1.0
        assert degrees(starmap_rotation(output, camera, scale, 0.5)[0], R_true) > 1.0
    assert 0 < mirrored_count < len(ds)  # about half of them


def test_the_network_and_loss_have_the_documented_shapes():
    net = StarMapNet("resnet18", "none", (32, 16, 16))
    out = net(torch.rand(2, 3, 64, 96))
    assert out.shape == (2, 5, 16, 24)
    hm, feat, mask = torch.rand(2, 16, 24), torch.rand(2, 4, 16, 24), torch.zeros(2, 16, 24)
    loss, hm_term, feat_term = starmap_loss(out, hm, feat, mask, feature_weight=3.0)
    assert float(feat_term) == 0 and float(loss) == pytest.approx(float(hm_term))  # no keypoint, no feature term
    assert float(hm_term) == pytest.approx(float(((out[:, 0] - hm) ** 2).sum() / 2), rel=1e-5)
    with pytest.raises(ValueError, match="multiples of 32"):
        net(torch.rand(1, 3, 50, 64))


def test_a_tiny_training_learns_and_evaluates_through_the_cli(tmp_path):
    """Toy boxes with their corners as keypoints: the loss falls, and the poses of the toy
    set are far better than chance; ``baseline train --mode starmap`` and ``baseline
    evaluate`` write the usual run folder, predictions and tables."""
    from nemopose.cli import main
    from nemopose.engine.toydata import write_toy_dataset

    data = tmp_path / "toy"
    write_toy_dataset(data, num_images=24, crop_size=(64, 64), num_subtypes=1, keypoints=True, fill=0.8)
    for split in ("test",):  # the toy set itself, under the name evaluate takes
        (data / "box" / split).mkdir()
        (data / "box" / split / "records.jsonl").write_bytes((data / "box" / "train" / "records.jsonl").read_bytes())
    manifest = json.loads((data / "manifest.json").read_text())
    manifest["categories"]["box"]["splits"]["test"] = 24
    (data / "manifest.json").write_text(json.dumps(manifest))
    runner = CliRunner()
    args = ["baseline", "train", "--data", str(data), "--mode", "starmap", "--out", str(tmp_path / "runs")]
    args += ["--backbone", "resnet18", "--pretrained", "none", "--epochs", "30", "--batch-size", "8", "--lr", "2e-3"]
    args += ["--lr-schedule", "constant", "--head-channels", "64,32,32", "--num-workers", "0", "--no-progress"]
    args += ["--device", "cpu", "--checkpoint-epochs", "0", "--feature-weight", "3"]
    result = runner.invoke(main, args, catch_exceptions=False)
    assert result.exit_code == 0, result.output
    lines = [json.loads(line) for line in (tmp_path / "runs" / "starmap" / "metrics.jsonl").read_text().splitlines()]
    assert lines[-1]["loss"] < 0.3 * lines[0]["loss"] and {"loss_heatmap", "loss_features"} <= set(lines[-1])
    result = runner.invoke(
        main,
        ["baseline", "evaluate", "--checkpoint", str(tmp_path / "runs"), "--data", str(data), "--splits", "test"]
        + ["--out", str(tmp_path / "eval"), "--device", "cpu", "--num-workers", "0", "--no-progress"],
        catch_exceptions=False,
    )
    assert result.exit_code == 0, result.output
    rows = [
        json.loads(line) for line in (tmp_path / "eval/predictions/box/test.starmap.jsonl").read_text().splitlines()
    ]
    assert len(rows) == 24 and all(r["method"] == "starmap" and r["peaks"] >= 3 for r in rows)
    errors = sorted(r["error_deg"] for r in rows)
    assert errors[len(errors) // 2] < 45.0  # a random rotation's median error is about 126 degrees
    metrics = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert "StarMap" in metrics and (tmp_path / "eval" / "table.md").is_file()
    # the first release's solver (weighted, isotropic) is not written into settings.json, so
    # folders made by it still resume; another alignment is recorded, and a bad one refused
    settings = json.loads((tmp_path / "eval/predictions/box/settings.json").read_text())
    assert "alignment" not in settings and "canonical_scales" not in settings
    result = runner.invoke(
        main,
        ["baseline", "evaluate", "--checkpoint", str(tmp_path / "runs"), "--data", str(data), "--splits", "test"]
        + ["--out", str(tmp_path / "eval_ransac"), "--device", "cpu", "--num-workers", "0", "--no-progress"]
        + ["--alignment", "ransac"],
        catch_exceptions=False,
    )
    assert result.exit_code == 0, result.output
    assert json.loads((tmp_path / "eval_ransac/predictions/box/settings.json").read_text())["alignment"] == "ransac"
    from nemopose.baseline.evaluate import evaluate_baseline
    from nemopose.eval.store import EvalError

    with pytest.raises(EvalError, match="alignment must be 'weighted' or 'ransac'"):
        evaluate_baseline(tmp_path / "runs", data, tmp_path / "eval_bad", alignment="median")
    # a corrupt keypoint scale (not a tensor, so no checksum covers it) is refused, naming the field
    from nemopose.baseline.checkpoint import load_baseline
    from nemopose.engine.checkpoint import CheckpointError

    path = sorted((tmp_path / "runs" / "starmap" / "checkpoints").glob("step_*.pt"))[-1]
    state = torch.load(path, weights_only=False)
    scales = state["keypoint_scales"]
    assert state["canonical_scales"] == {"box": [scales["box"]] * 3}  # isotropic: the default
    for bad in (float("nan"), 0.0, -1.0, "1"):
        state["keypoint_scales"] = {"box": bad}
        torch.save(state, tmp_path / "bad.pt")
        with pytest.raises(CheckpointError, match="keypoint_scales.box' must be a positive number"):
            load_baseline(tmp_path / "bad.pt")
    state["keypoint_scales"] = scales
    for bad in ([1.0, 1.0], [1.0, 0.0, 1.0], [1.0, float("inf"), 1.0], "1,1,1", [True, 1.0, 1.0]):
        state["canonical_scales"] = {"box": bad}
        torch.save(state, tmp_path / "bad.pt")
        with pytest.raises(CheckpointError, match="canonical_scales.box' must be three positive numbers"):
            load_baseline(tmp_path / "bad.pt")
    del state["canonical_scales"]  # a checkpoint from before them: the keypoint scale on every axis
    torch.save(state, tmp_path / "old.pt")
    assert load_baseline(tmp_path / "old.pt").canonical_scales == {"box": (scales["box"],) * 3}
