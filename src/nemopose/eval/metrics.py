"""Pose metrics and the tables that report them (as the NeMo paper reports them).

* error: the geodesic angle between the predicted and the ground-truth rotation
  ``R = Rz(theta) Rx(elevation - pi/2) Rz(-azimuth)`` (``nemopose.geometry``);
* Acc pi/6, Acc pi/18: the share of images whose error is *strictly* below the threshold;
* MedErr: the median error in degrees (for an even count, the mean of the two middle
  values);
* the mean over classes weights every class by its image count (for the accuracies this
  equals the pooled accuracy; for MedErr it is the count-weighted mean of the class
  medians, not the pooled median).

Tables follow the paper: Table 1 has one row per model and the columns
``Acc pi/6 L0-L3 | Acc pi/18 L0-L3 | MedErr L0-L3``; the per-category tables (the
paper's appendix) have one row per metric and a column per class plus "Mean".
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import Iterable, Mapping, Sequence

import torch

from ..geometry import pose_to_rotation, rotation_error

__all__ = [
    "LEVEL_SPLITS",
    "PoseMetrics",
    "pose_errors",
    "summarize",
    "metrics_by_category",
    "class_mean",
    "table1_markdown",
    "category_table_markdown",
    "category_columns_markdown",
    "levels_with_data",
    "occluder_table_markdown",
    "OCCLUDER_FIELDS",
]

#: Occlusion level -> split name, the columns L0-L3 of the paper's tables.
LEVEL_SPLITS = {"L0": "test", "L1": "test_L1", "L2": "test_L2", "L3": "test_L3"}

_THRESHOLDS = {"acc_pi_6": math.pi / 6, "acc_pi_18": math.pi / 18}


#: The occluder localisation figures of an occluded split (:mod:`nemopose.eval.occluders`).
OCCLUDER_FIELDS = ("iou", "precision", "recall", "clutter_wins_gt", "images")


@dataclass(frozen=True)
class PoseMetrics:
    """Metrics of a set of images: accuracies as fractions in [0, 1], MedErr in degrees;
    ``occluder``: for an occluded split of a model with an occluder map, its localisation
    (:func:`nemopose.eval.occluders.pooled_occluder_metrics`: ``iou``, ``precision``,
    ``recall``, ``clutter_wins_gt`` as fractions or None, ``images``), else None."""

    count: int
    acc_pi_6: float
    acc_pi_18: float
    median_error_deg: float
    occluder: dict | None = None

    def to_json(self) -> dict:
        out = asdict(self)
        if self.occluder is None:
            out.pop("occluder")
        return out

    @classmethod
    def from_json(cls, values, where: str) -> "PoseMetrics":
        """The metrics of a ``metrics.json`` entry; ValueError naming ``where`` when it is
        not an object of the four fields with numbers (null for NaN), and optionally the
        ``occluder`` object."""
        fields = ("count", "acc_pi_6", "acc_pi_18", "median_error_deg")
        if not isinstance(values, Mapping) or not set(fields) <= set(values) <= {*fields, "occluder"}:
            raise ValueError(
                f"{where}: expected an object with the fields {', '.join(fields)} (and 'occluder'); got {values!r}"
            )
        numbers = {}
        for name in fields:
            value = values[name]
            if value is None and name != "count":
                value = math.nan  # json.dumps writes NaN; other writers write null
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"{where}: field {name!r}: expected a number; got {value!r}")
            numbers[name] = value
        occluder = values.get("occluder")
        if occluder is not None and not (
            isinstance(occluder, Mapping)
            and set(occluder) == set(OCCLUDER_FIELDS)
            and all(v is None or (isinstance(v, (int, float)) and not isinstance(v, bool)) for v in occluder.values())
        ):
            raise ValueError(
                f"{where}: field 'occluder': expected an object of {', '.join(OCCLUDER_FIELDS)}; got {occluder!r}"
            )
        return cls(
            int(numbers["count"]),
            float(numbers["acc_pi_6"]),
            float(numbers["acc_pi_18"]),
            float(numbers["median_error_deg"]),
            dict(occluder) if occluder is not None else None,
        )


def pose_errors(pred, gt) -> torch.Tensor:
    """Rotation errors in radians.

    Args:
        pred, gt: ``(azimuth, elevation, theta)`` triples of (N,) tensors or sequences,
            radians.
    Returns:
        (N,) float64 geodesic angles in [0, pi].
    """
    as64 = lambda v: torch.as_tensor(v, dtype=torch.float64, device="cpu")  # noqa: E731
    R_pred = pose_to_rotation(*(as64(v) for v in pred))
    R_gt = pose_to_rotation(*(as64(v) for v in gt))
    return rotation_error(R_pred, R_gt)


def summarize(errors_rad) -> PoseMetrics:
    """Acc pi/6, Acc pi/18 (strictly below) and MedErr (degrees) of (N,) errors in radians.

    An empty set gives count 0 and NaN metrics.
    """
    errors = torch.as_tensor(errors_rad, dtype=torch.float64).reshape(-1)
    n = errors.numel()
    if n == 0:
        return PoseMetrics(0, math.nan, math.nan, math.nan)
    if not torch.isfinite(errors).all():
        raise ValueError("pose errors must be finite")
    ordered = errors.sort().values
    mid = n // 2
    median = ordered[mid] if n % 2 else 0.5 * (ordered[mid - 1] + ordered[mid])
    return PoseMetrics(
        count=n,
        acc_pi_6=float((errors < _THRESHOLDS["acc_pi_6"]).double().mean()),
        acc_pi_18=float((errors < _THRESHOLDS["acc_pi_18"]).double().mean()),
        median_error_deg=math.degrees(float(median)),
    )


def class_mean(per_class: Iterable[PoseMetrics]) -> PoseMetrics:
    """The mean over classes, each weighted by its image count (empty classes skipped)."""
    items = [m for m in per_class if m.count > 0]
    total = sum(m.count for m in items)
    if total == 0:
        return PoseMetrics(0, math.nan, math.nan, math.nan)
    weighted = lambda name: sum(getattr(m, name) * m.count for m in items) / total  # noqa: E731
    return PoseMetrics(total, weighted("acc_pi_6"), weighted("acc_pi_18"), weighted("median_error_deg"))


def metrics_by_category(rows: Iterable[Mapping]) -> dict[str, dict[str, PoseMetrics]]:
    """Group prediction rows by category and split and summarise each group.

    Args:
        rows: mappings with ``category``, ``split`` and ``error`` (radians), and for
            occluded images the occluder counts of :func:`nemopose.eval.occluders.occluder_counts`.
    Returns:
        ``{split: {category: PoseMetrics, ..., "mean": class mean}}``.
    """
    from .occluders import pooled_occluder_metrics

    groups: dict[str, dict[str, list[Mapping]]] = {}
    for row in rows:
        groups.setdefault(row["split"], {}).setdefault(row["category"], []).append(row)
    out: dict[str, dict[str, PoseMetrics]] = {}
    for split, by_cat in sorted(groups.items()):
        table = {
            cat: replace(summarize([float(r["error"]) for r in cat_rows]), occluder=pooled_occluder_metrics(cat_rows))
            for cat, cat_rows in sorted(by_cat.items())
        }
        # the mean pools the occluder counts of every category (as the accuracies pool their images)
        everything = [r for cat_rows in by_cat.values() for r in cat_rows]
        table["mean"] = replace(class_mean(table.values()), occluder=pooled_occluder_metrics(everything))
        out[split] = table
    return out


def _cell(value: float, percent: bool) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{100 * value:.1f}" if percent else f"{value:.1f}"


def table1_markdown(
    models: Mapping[str, Mapping[str, PoseMetrics]], levels: Sequence[str] = ("L0", "L1", "L2", "L3")
) -> str:
    """The paper's Table 1: one row per model, Acc pi/6 | Acc pi/18 | MedErr per level.

    Args:
        models: model name -> ``{split: PoseMetrics}`` (usually the class means); the
            level columns read the splits of :data:`LEVEL_SPLITS`. Missing cells print "-".
    """
    metric_cols = (
        ("Acc pi/6 ↑", "acc_pi_6", True),
        ("Acc pi/18 ↑", "acc_pi_18", True),
        ("MedErr ↓", "median_error_deg", False),
    )
    header = ["Model"] + [f"{title} {lv}" for title, _, _ in metric_cols for lv in levels]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] + [":---:"] * (len(header) - 1)) + "|"]
    for name, by_split in models.items():
        cells = [name]
        for _, attr, percent in metric_cols:
            for lv in levels:
                m = by_split.get(LEVEL_SPLITS.get(lv, lv))
                cells.append(_cell(getattr(m, attr), percent) if m is not None and m.count else "-")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def occluder_table_markdown(
    models: Mapping[str, Mapping[str, PoseMetrics]], levels: Sequence[str] = ("L1", "L2", "L3")
) -> str:
    """Occluder localisation per model and occluded level: IoU, precision and recall of the
    predicted occluder map with the truly occluded part of the object, and the share of
    that part where the clutter model wins at the true pose (percent); "" when no model
    has the figures (e.g. only baselines, or no occluded split)."""
    rows = {
        name: by
        for name, by in models.items()
        if any((m := by.get(LEVEL_SPLITS.get(lv, lv))) is not None and m.occluder for lv in levels)
    }
    if not rows:
        return ""
    cols = (
        ("IoU", "iou"),
        ("precision", "precision"),
        ("recall", "recall"),
        ("clutter wins at true pose", "clutter_wins_gt"),
    )
    header = ["Model"] + [f"{title} {lv}" for title, _ in cols for lv in levels]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] + [":---:"] * (len(header) - 1)) + "|"]
    for name, by_split in rows.items():
        cells = [name]
        for _, key in cols:
            for lv in levels:
                m = by_split.get(LEVEL_SPLITS.get(lv, lv))
                cells.append(_cell(m.occluder[key], True) if m is not None and m.occluder else "-")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def levels_with_data(
    models: Mapping[str, Mapping[str, PoseMetrics]], levels: Sequence[str] = tuple(LEVEL_SPLITS)
) -> tuple[str, ...]:
    """The ``levels`` that some model has images of (all of them when none has): an
    ObjectNet3D table has no occluded levels to show."""
    present = tuple(
        lv
        for lv in levels
        if any((m := by.get(LEVEL_SPLITS.get(lv, lv))) is not None and m.count for by in models.values())
    )
    return present or tuple(levels)


def category_columns_markdown(models: Mapping[str, Mapping[str, PoseMetrics]], metric: str = "acc_pi_6") -> str:
    """One split's table as the paper gives ObjectNet3D's: a row per model, a column per
    category and "Mean", cells of one ``metric`` (``acc_pi_6``, ``acc_pi_18`` or
    ``median_error_deg``). ``models``: name -> ``{category: PoseMetrics, "mean": ...}``."""
    cats = sorted({c for by in models.values() for c in by if c != "mean"})
    percent = metric != "median_error_deg"
    header = ["Model"] + cats + ["Mean"]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] + [":---:"] * (len(header) - 1)) + "|"]
    for name, by in models.items():
        cells = [by.get(c) for c in cats] + [by.get("mean")]
        lines.append(
            "| "
            + " | ".join(
                [name] + [_cell(getattr(m, metric), percent) if m is not None and m.count else "-" for m in cells]
            )
            + " |"
        )
    return "\n".join(lines) + "\n"


def category_table_markdown(per_category: Mapping[str, PoseMetrics], title: str = "") -> str:
    """One split's per-category table (the paper's appendix): rows Acc pi/6, Acc pi/18,
    MedErr and the image count; a column per category and "Mean" last."""
    cats = [c for c in per_category if c != "mean"] + (["mean"] if "mean" in per_category else [])
    header = [title or "Metric"] + [("Mean" if c == "mean" else c) for c in cats]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] + [":---:"] * len(cats)) + "|"]
    for label, attr, percent in (
        ("Acc pi/6 ↑", "acc_pi_6", True),
        ("Acc pi/18 ↑", "acc_pi_18", True),
        ("MedErr ↓", "median_error_deg", False),
    ):
        lines.append("| " + " | ".join([label] + [_cell(getattr(per_category[c], attr), percent) for c in cats]) + " |")
    lines.append("| " + " | ".join(["Images"] + [str(per_category[c].count) for c in cats]) + " |")
    return "\n".join(lines) + "\n"
