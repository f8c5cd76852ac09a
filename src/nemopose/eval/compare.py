"""Paired comparison of two evaluated models on the same test images.

A test set of 100 images measures an accuracy near 75 % with a binomial standard error
of about 4 points, so a few points between two models can be chance. Both models were
run on the same images, which makes the comparison *paired*: per image ``d_i = 1[A right]
- 1[B right]``, and the accuracy difference is the mean of ``d``. Its confidence
interval comes from a paired bootstrap over images (``scipy.stats.bootstrap`` with
``paired=True``, percentile method, a fixed seed so reports are reproducible).

"Right" is the metrics' rule: the rotation error strictly below the threshold (pi/6 for
Acc pi/6). Images are matched by ``(category, id)``; the accuracy pooled over categories
equals the tables' image-weighted class mean.

Prediction files are ``<eval dir>/predictions/<category>/<split>.<mode>.jsonl``
(``nemopose evaluate`` and ``nemopose baseline evaluate`` both write them). A folder
with several modes of a split (NeMo's ``given`` and ``all``) is read in mode ``given``.
Two folders must hold the same images: the same keys, and for each key the same
ground-truth angles (equal ids from two benchmark draws are different images).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .reports import rotation_error_of
from .store import EvalError, prediction_files, read_predictions

__all__ = ["AccuracyDifference", "accuracy_difference", "split_errors", "compare_evaluations", "comparison_markdown"]


@dataclass(frozen=True)
class AccuracyDifference:
    """Accuracy of A minus accuracy of B on the same images (fractions in [-1, 1])."""

    split: str
    count: int
    """Images both models predicted (all of them: the sets must agree)."""
    accuracy_a: float
    accuracy_b: float
    difference: float
    low: float
    """Lower bound of the ``confidence`` interval of ``difference`` (NaN for < 2 images)."""
    high: float
    confidence: float

    def to_json(self) -> dict:
        """A dict with NaN as None (strict JSON)."""
        return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in asdict(self).items()}

    def interval(self) -> str | None:
        """``"-4.0 to +18.0"``: the interval in points (None without one)."""
        return None if math.isnan(self.low) else f"{_points(self.low, True)} to {_points(self.high, True)}"

    def summary(self) -> str:
        """``"+7.0 (-4.0 to +18.0)"``: the difference and its interval in points."""
        return f"{_points(self.difference, True)} ({self.interval() or 'no interval'})"


def accuracy_difference(
    errors_a: Mapping,
    errors_b: Mapping,
    *,
    threshold: float = math.pi / 6,
    confidence: float = 0.95,
    split: str = "",
    n_resamples: int = 9999,
    seed: int = 0,
) -> AccuracyDifference:
    """Paired accuracy difference of two models with a bootstrap confidence interval.

    Args:
        errors_a, errors_b: image key -> rotation error in radians; the same keys.
        threshold: an image is right when its error is strictly below this (radians).
        confidence: level of the interval, in (0, 1).
        split: a label carried into the result.
        n_resamples, seed: the bootstrap's resamples and random seed.
    Raises:
        ValueError: the key sets differ (the message names how many and one example), or
            a bad threshold / confidence.
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1); got {confidence}")
    if not threshold > 0.0:
        raise ValueError(f"threshold must be positive; got {threshold}")
    only_a = set(errors_a) - set(errors_b)
    only_b = set(errors_b) - set(errors_a)
    if only_a or only_b:
        side, missing = ("B", only_a) if only_a else ("A", only_b)
        example = sorted(missing, key=str)[0]
        raise ValueError(
            f"{split or 'the split'}: the two models were not run on the same images "
            f"({len(missing)} images missing from {side}, e.g. {example})"
        )
    keys = sorted(errors_a, key=str)
    right_a = np.array([float(errors_a[k]) < threshold for k in keys], dtype=np.float64)
    right_b = np.array([float(errors_b[k]) < threshold for k in keys], dtype=np.float64)
    n = len(keys)
    if n == 0:
        return AccuracyDifference(split, 0, math.nan, math.nan, math.nan, math.nan, math.nan, confidence)
    diff = float(right_a.mean() - right_b.mean())
    low = high = math.nan
    if n >= 2:
        from scipy.stats import bootstrap

        result = bootstrap(
            (right_a, right_b),
            lambda a, b, axis: a.mean(axis=axis) - b.mean(axis=axis),
            paired=True,
            vectorized=True,
            method="percentile",
            confidence_level=confidence,
            n_resamples=n_resamples,
            random_state=np.random.default_rng(seed),
        )
        low, high = float(result.confidence_interval.low), float(result.confidence_interval.high)
    return AccuracyDifference(split, n, float(right_a.mean()), float(right_b.mean()), diff, low, high, confidence)


def _prediction_files(eval_dir: Path) -> dict[str, dict[str, list[Path]]]:
    """split -> mode -> merged prediction files over all categories (unmerged shards of a
    run in progress, ``<split>.<mode>.rank<k>.jsonl``, are left out)."""
    files: dict[str, dict[str, list[Path]]] = {}
    root = eval_dir / "predictions"
    for cat_dir in sorted(p for p in root.iterdir() if p.is_dir()) if root.is_dir() else []:
        for file in prediction_files(cat_dir):
            if file.rank is None:
                files.setdefault(file.split, {}).setdefault(file.mode, []).append(file.path)
    return files


def split_errors(eval_dir, split: str) -> dict[tuple[str, str], float]:
    """``(category, id) -> error`` (radians) of one split of an evaluation folder.

    Raises:
        EvalError: no prediction file of ``split``, several modes without ``given``, or
            a row without a finite ``error`` (naming the file and the id).
    """
    return {key: error for key, (error, _) in _split_predictions(eval_dir, split).items()}


_GT_FIELDS = ("gt_azimuth", "gt_elevation", "gt_theta")


def _split_predictions(eval_dir, split: str, files: dict | None = None) -> dict[tuple[str, str], tuple[float, tuple]]:
    """``(category, id) -> (error, ground-truth angles or None)``; see :func:`split_errors`.
    ``files``: the folder's :func:`_prediction_files`, when the caller has them."""
    eval_dir = Path(eval_dir)
    by_mode = (files if files is not None else _prediction_files(eval_dir)).get(split, {})
    if not by_mode:
        raise EvalError(
            f"{eval_dir}: no predictions of split {split!r} (expected predictions/<category>/{split}.<mode>.jsonl)"
        )
    if "given" in by_mode:
        mode = "given"
    elif len(by_mode) == 1:
        (mode,) = by_mode
    else:
        raise EvalError(
            f"{eval_dir}: split {split!r} has predictions in modes {sorted(by_mode)}; cannot tell which to compare"
        )
    errors = {}
    for path in by_mode[mode]:
        category = path.parent.name
        for row in read_predictions(path):
            error = rotation_error_of(row, path)
            gt = tuple(float(row[k]) for k in _GT_FIELDS) if all(k in row for k in _GT_FIELDS) else None
            key = (category, str(row["id"]))
            if key in errors:
                raise EvalError(f"{path}: image {row['id']!r} has two predictions; remove one of the lines")
            errors[key] = (error, gt)
    return errors


def _check_same_images(a: dict, b: dict, where: str) -> None:
    """Equal ids can still be different images (two benchmark draws): compare the poses."""
    for key in sorted(set(a) & set(b), key=str):
        gt_a, gt_b = a[key][1], b[key][1]
        if gt_a is not None and gt_b is not None and not np.allclose(gt_a, gt_b, atol=1e-5):
            raise EvalError(
                f"{where}: image {key[1]!r} ({key[0]}) has different ground-truth poses in the two folders; "
                "were they evaluated on different data?"
            )


def compare_evaluations(
    eval_a,
    eval_b,
    splits: Sequence[str] | None = None,
    *,
    threshold: float = math.pi / 6,
    confidence: float = 0.95,
    seed: int = 0,
) -> list[AccuracyDifference]:
    """:func:`accuracy_difference` of two evaluation folders, split by split.

    Args:
        eval_a, eval_b: folders written by ``nemopose evaluate`` / ``baseline evaluate``.
        splits: the splits to compare; None: every split both folders have, sorted.
    Raises:
        EvalError: a split missing from a folder, or the two ran on different images.
    """
    eval_a, eval_b = Path(eval_a), Path(eval_b)
    files_a, files_b = _prediction_files(eval_a), _prediction_files(eval_b)
    for folder, files in ((eval_a, files_a), (eval_b, files_b)):
        if not files:
            raise EvalError(
                f"{folder}: holds no predictions (predictions/<category>/<split>.<mode>.jsonl); expected the --out "
                "folder of a finished nemopose evaluate or baseline evaluate"
            )
    if splits is None:
        splits = sorted(files_a.keys() & files_b.keys())
        if not splits:
            raise EvalError(f"{eval_a} and {eval_b} have no evaluated split in common")
    out = []
    for split in splits:
        a, b = _split_predictions(eval_a, split, files_a), _split_predictions(eval_b, split, files_b)
        _check_same_images(a, b, f"{eval_a} vs {eval_b}, {split}")
        errors_a = {k: e for k, (e, _) in a.items()}
        errors_b = {k: e for k, (e, _) in b.items()}
        try:
            out.append(
                accuracy_difference(
                    errors_a, errors_b, threshold=threshold, confidence=confidence, split=split, seed=seed
                )
            )
        except ValueError as err:
            raise EvalError(f"{eval_a} vs {eval_b}: {err}") from err
    return out


def _points(x: float, signed: bool = False) -> str:
    if math.isnan(x):
        return "-"
    return f"{100 * x:+.1f}" if signed else f"{100 * x:.1f}"


def comparison_markdown(rows: Sequence[AccuracyDifference], name_a: str = "A", name_b: str = "B") -> str:
    """A markdown table: split, images, both accuracies, the difference and its interval (points)."""
    level = f"{100 * rows[0].confidence:.0f} %" if rows else "95 %"
    lines = [
        f"| split | images | {name_a} | {name_b} | difference | {level} interval |",
        "|---|:---:|:---:|:---:|:---:|:---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r.split} | {r.count} | {_points(r.accuracy_a)} | {_points(r.accuracy_b)} | "
            f"{_points(r.difference, True)} "
            f"| {r.interval() or '-'} |"
        )
    return "\n".join(lines) + "\n"
