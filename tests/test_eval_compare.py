"""Paired accuracy differences: hand cases, a slow bootstrap oracle, the prediction-file
reader on files in the evaluators' format, and the `nemopose compare` command."""

import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from nemopose.cli import main
from nemopose.eval import EvalError
from nemopose.eval.compare import accuracy_difference, compare_evaluations, comparison_markdown, split_errors

PI6 = math.pi / 6


def _errors(right, offset=0):
    """Image key -> error: 0.1 rad where right, 1.0 rad where wrong."""
    return {("car", f"img{i + offset:04d}"): (0.1 if r else 1.0) for i, r in enumerate(right)}


def test_difference_and_its_interval_hand_case():
    a = _errors([1] * 7 + [0] * 3)
    b = _errors([1] * 5 + [0] * 5)
    d = accuracy_difference(a, b, split="test")
    assert (d.count, d.accuracy_a, d.accuracy_b) == (10, 0.7, 0.5)
    assert d.difference == pytest.approx(0.2)
    # per image d is 0 on 8 images and +1 on 2: no resample can give a negative difference
    assert d.low == pytest.approx(0.0) and d.low <= d.difference <= d.high <= 0.5 + 1e-12
    assert d.split == "test" and d.confidence == 0.95
    assert d.summary() == f"+20.0 (+0.0 to +{100 * d.high:.1f})"


def test_identical_models_differ_by_exactly_zero():
    a = _errors([1, 0, 1, 1, 0, 1])
    d = accuracy_difference(a, dict(a))
    assert (d.difference, d.low, d.high) == (0.0, 0.0, 0.0)


def test_threshold_is_strict():
    a = {("car", "x"): PI6, ("car", "y"): PI6 - 1e-9}
    b = {("car", "x"): 3.0, ("car", "y"): 3.0}
    assert accuracy_difference(a, b).accuracy_a == 0.5


def test_swapping_the_models_mirrors_the_interval():
    rng = np.random.default_rng(3)
    right_a, right_b = rng.random(80) < 0.7, rng.random(80) < 0.55
    ab = accuracy_difference(_errors(right_a), _errors(right_b), seed=5)
    ba = accuracy_difference(_errors(right_b), _errors(right_a), seed=5)
    assert ba.difference == pytest.approx(-ab.difference)
    assert (ba.low, ba.high) == pytest.approx((-ab.high, -ab.low), abs=1e-9)


def test_more_images_narrow_the_interval():
    pattern = [1, 1, 0, 1, 0, 1, 1, 0, 0, 1]
    other = [1, 0, 0, 1, 1, 0, 1, 0, 0, 0]
    small = accuracy_difference(_errors(pattern * 5), _errors(other * 5))
    large = accuracy_difference(_errors(pattern * 40), _errors(other * 40))
    assert small.difference == pytest.approx(large.difference)
    assert large.high - large.low < 0.6 * (small.high - small.low)


def test_interval_matches_a_slow_paired_bootstrap():
    """Oracle: resample images with replacement, percentile interval of the mean of d."""
    rng = np.random.default_rng(0)
    right_a = rng.random(120) < 0.75
    right_b = np.where(rng.random(120) < 0.8, right_a, rng.random(120) < 0.5)  # correlated, as real models are
    fast = accuracy_difference(_errors(right_a), _errors(right_b), seed=1)
    d = right_a.astype(float) - right_b.astype(float)
    boot = np.empty(20000)
    for k in range(boot.size):
        boot[k] = d[rng.integers(0, d.size, d.size)].mean()
    low, high = np.percentile(boot, [2.5, 97.5])
    assert fast.difference == pytest.approx(d.mean())
    assert fast.low == pytest.approx(low, abs=0.02) and fast.high == pytest.approx(high, abs=0.02)


def test_different_image_sets_are_refused_naming_the_count():
    a = _errors([1, 1, 0])
    b = _errors([1, 0])
    with pytest.raises(ValueError, match=r"test_L3: .*1 images missing from B, e.g. \('car', 'img0002'\)"):
        accuracy_difference(a, b, split="test_L3")
    with pytest.raises(ValueError, match="confidence"):
        accuracy_difference(a, a, confidence=1.0)


def test_single_image_has_no_interval():
    d = accuracy_difference(_errors([1]), _errors([0]))
    assert d.difference == 1.0 and math.isnan(d.low) and math.isnan(d.high)
    assert "| - |" in comparison_markdown([d])
    assert d.summary() == "+100.0 (no interval)"
    assert d.to_json()["low"] is None and d.to_json()["difference"] == 1.0


# -- evaluation folders in the evaluators' format ------------------------------------------


def _write(eval_dir, category, split, mode, rows):
    folder = eval_dir / "predictions" / category
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{split}.{mode}.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def _rows(split, errors, gt_azimuth=0.5):
    return [
        {
            "id": f"{split}_{i:06d}",
            "split": split,
            "category": "car",
            "error": e,
            "error_deg": math.degrees(e),
            "gt_azimuth": gt_azimuth + i,
            "gt_elevation": 0.1,
            "gt_theta": 0.0,
        }
        for i, e in enumerate(errors)
    ]


@pytest.fixture
def folders(tmp_path):
    nemo, base = tmp_path / "nemo", tmp_path / "baseline"
    for split in ("test", "test_L3"):
        _write(nemo, "car", split, "given", _rows(split, [0.1, 0.1, 0.1, 1.0]))
        _write(nemo, "car", split, "all", _rows(split, [1.0, 1.0, 1.0, 1.0]))  # w/o subtype: must not be read
        _write(base, "car", split, "classify", _rows(split, [0.1, 1.0, 1.0, 1.0]))
    # an unmerged shard of a run in progress is not a mode
    _write(nemo, "car", "test", "given.rank1", _rows("test", [1.0]))
    return nemo, base


def test_compare_evaluations_reads_given_mode_and_pairs_images(folders):
    nemo, base = folders
    rows = compare_evaluations(nemo, base)
    assert [r.split for r in rows] == ["test", "test_L3"]
    assert all((r.count, r.accuracy_a, r.accuracy_b) == (4, 0.75, 0.25) for r in rows)
    assert split_errors(nemo, "test")[("car", "test_000003")] == 1.0


def test_compare_evaluations_errors_name_the_folder(folders, tmp_path):
    nemo, base = folders
    with pytest.raises(EvalError, match="no predictions of split 'test_L1'"):
        compare_evaluations(nemo, base, ["test_L1"])
    other = tmp_path / "other-draw"
    _write(other, "car", "test", "classify", _rows("test", [0.1, 1.0, 1.0, 1.0], gt_azimuth=2.0))
    with pytest.raises(EvalError, match="different ground-truth poses"):
        compare_evaluations(nemo, other, ["test"])
    two_modes = tmp_path / "two-modes"
    _write(two_modes, "car", "test", "classify", _rows("test", [0.1]))
    _write(two_modes, "car", "test", "soft", _rows("test", [0.1]))
    with pytest.raises(EvalError, match=r"modes \['classify', 'soft'\]"):
        split_errors(two_modes, "test")
    broken = tmp_path / "broken"
    _write(broken, "car", "test", "given", [{"id": "a", "split": "test", "category": "car"}])
    with pytest.raises(
        EvalError, match=r"test.given.jsonl: prediction 'a' has no rotation 'error' in \[0, pi\] \(got None\)"
    ):
        split_errors(broken, "test")
    for error in (-5.0, 100.0):  # radians out of range: -5 would have counted as correct
        _write(broken, "car", "test", "given", [{"id": "a", "split": "test", "category": "car", "error": error}])
        with pytest.raises(EvalError, match=rf"prediction 'a' has no rotation 'error' in \[0, pi\] \(got {error}\)"):
            split_errors(broken, "test")
    twice = tmp_path / "twice"
    _write(twice, "car", "test", "given", [{"id": "a", "split": "test", "category": "car", "error": 0.1}] * 2)
    with pytest.raises(EvalError, match=r"test.given.jsonl: image 'a' has two predictions"):
        split_errors(twice, "test")


def test_compare_command(folders, tmp_path):
    nemo, base = folders
    result = CliRunner().invoke(
        main, ["compare", str(nemo), str(base), "--splits", "test_L3", "--name-a", "NeMo", "--name-b", "Res18"]
    )
    assert result.exit_code == 0, result.output
    lines = result.output.strip().splitlines()
    assert lines[0] == "Accuracy (rotation error below 30 degrees), in percent:"
    assert lines[2].startswith("| split | images | NeMo | Res18 | difference | 95 % interval |")
    assert lines[4].startswith("| test_L3 | 4 | 75.0 | 25.0 | +50.0 |")
    # a folder that is not an evaluation is named as such
    run = tmp_path / "a-run-folder"
    run.mkdir()
    wrong = CliRunner().invoke(main, ["compare", str(nemo), str(run)])
    assert wrong.exit_code == 1 and f"{run}: holds no predictions" in wrong.output
    bad = CliRunner().invoke(main, ["compare", str(nemo), str(base), "--splits", "test_L1"])
    assert bad.exit_code != 0 and "no predictions of split 'test_L1'" in bad.output and "Traceback" not in bad.output
    empty = CliRunner().invoke(main, ["compare", str(nemo), str(base), "--splits", " , "])
    assert empty.exit_code == 2 and "give at least one split" in empty.output
