"""Pose metrics against hand-computed values, and the table layouts."""

import math

import pytest
import torch

from nemopose.eval.metrics import (
    PoseMetrics,
    category_table_markdown,
    class_mean,
    metrics_by_category,
    pose_errors,
    summarize,
    table1_markdown,
)

rad = math.radians


def test_pose_errors_hand_cases():
    gt = ([rad(40)], [rad(10)], [rad(-5)])
    assert pose_errors(gt, gt).item() == pytest.approx(0.0, abs=1e-7)
    # a pure in-plane turn is the angle itself
    assert math.degrees(pose_errors(([rad(40)], [rad(10)], [rad(20)]), gt).item()) == pytest.approx(25.0)
    # at elevation 0 an azimuth change is a rotation about the object's up axis
    assert math.degrees(pose_errors(([rad(57)], [0.0], [0.0]), ([rad(20)], [0.0], [0.0])).item()) == pytest.approx(37.0)
    # azimuth 350 vs 10 is 20 degrees, not 340
    assert math.degrees(pose_errors(([rad(350)], [0.0], [0.0]), ([rad(10)], [0.0], [0.0])).item()) == pytest.approx(
        20.0
    )
    # the view from behind is 180 degrees off
    assert math.degrees(pose_errors(([rad(180)], [0.0], [0.0]), ([0.0], [0.0], [0.0])).item()) == pytest.approx(180.0)
    # top view: only theta - azimuth matters
    top = pose_errors(([0.3], [math.pi / 2], [0.3]), ([0.0], [math.pi / 2], [0.0]))
    assert top.item() == pytest.approx(0.0, abs=1e-6)


def test_summarize_thresholds_are_strict_and_median_is_exact():
    errors = torch.tensor([5.0, 10.0, 29.9, 30.0, 45.0], dtype=torch.float64) * math.pi / 180
    m = summarize(errors)
    assert m.count == 5
    assert m.acc_pi_6 == pytest.approx(3 / 5)  # 30 is not below pi/6
    assert m.acc_pi_18 == pytest.approx(1 / 5)  # 10 is not below pi/18
    assert m.median_error_deg == pytest.approx(29.9)
    even = summarize(torch.tensor([1.0, 4.0, 2.0, 8.0]) * math.pi / 180)
    assert even.median_error_deg == pytest.approx(3.0)
    empty = summarize([])
    assert empty.count == 0 and math.isnan(empty.acc_pi_6)
    with pytest.raises(ValueError, match="finite"):
        summarize([float("nan")])


def test_class_mean_is_weighted_by_image_count():
    a = PoseMetrics(count=2, acc_pi_6=0.5, acc_pi_18=0.0, median_error_deg=10.0)
    b = PoseMetrics(count=6, acc_pi_6=1.0, acc_pi_18=0.5, median_error_deg=2.0)
    m = class_mean([a, b, PoseMetrics(0, math.nan, math.nan, math.nan)])
    assert m.count == 8
    assert m.acc_pi_6 == pytest.approx(7 / 8)
    assert m.acc_pi_18 == pytest.approx(3 / 8)
    assert m.median_error_deg == pytest.approx((2 * 10 + 6 * 2) / 8)


def test_metrics_by_category_groups_and_pools_accuracy():
    rows = [dict(category="car", split="test", error=rad(e)) for e in (1, 2, 40)]
    rows += [dict(category="bus", split="test", error=rad(e)) for e in (50, 60)]
    rows += [dict(category="car", split="test_L1", error=rad(3))]
    out = metrics_by_category(rows)
    assert set(out) == {"test", "test_L1"}
    assert out["test"]["car"].acc_pi_6 == pytest.approx(2 / 3)
    assert out["test"]["bus"].acc_pi_6 == 0.0
    # the weighted class mean of accuracies equals the pooled accuracy
    assert out["test"]["mean"].acc_pi_6 == pytest.approx(2 / 5)
    assert out["test"]["mean"].median_error_deg == pytest.approx((3 * 2 + 2 * 55) / 5)
    assert out["test_L1"]["mean"].count == 1


def test_table1_layout():
    m0 = PoseMetrics(10, 0.867, 0.632, 8.2)
    m2 = PoseMetrics(10, 0.652, 0.345, 20.24)
    text = table1_markdown({"NeMo-MultiCuboid": {"test": m0, "test_L2": m2}})
    header, rule, row = text.strip().splitlines()
    assert header.count("|") == 14  # model + 12 metric columns
    assert header.split("|")[1:5] == [" Model ", " Acc pi/6 ↑ L0 ", " Acc pi/6 ↑ L1 ", " Acc pi/6 ↑ L2 "]
    cells = [c.strip() for c in row.split("|")[1:-1]]
    assert cells == ["NeMo-MultiCuboid", "86.7", "-", "65.2", "-", "63.2", "-", "34.5", "-", "8.2", "-", "20.2", "-"]


def test_category_table_layout():
    per = {"car": PoseMetrics(4, 1.0, 0.75, 2.5), "bus": PoseMetrics(2, 0.5, 0.0, 31.0)}
    per["mean"] = class_mean(per.values())
    lines = category_table_markdown(per, "L0").strip().splitlines()
    assert lines[0] == "| L0 | car | bus | Mean |"
    assert lines[2] == "| Acc pi/6 ↑ | 100.0 | 50.0 | 83.3 |"
    assert lines[-1] == "| Images | 4 | 2 | 6 |"
