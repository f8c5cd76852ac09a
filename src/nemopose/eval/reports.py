"""The reports of evaluation folders: ``metrics.json`` and ``table.md`` of one folder
(:func:`write_reports`, from every prediction file in it), and the tables of several
(:func:`combined_tables`, ``nemopose table``).

Models are named by each category's ``settings.json`` (``model``); NeMo's mode ``all``
("w/o subtype") is reported as a model of its own, ``<name> w/o subtype``. Lines without a
``mode`` (the baseline's) are listed under the plain name. The metrics themselves are
:mod:`nemopose.eval.metrics`'s, so every model is measured identically.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Sequence

from ..data.format import atomic_write_text
from .metrics import (
    LEVEL_SPLITS,
    PoseMetrics,
    category_columns_markdown,
    category_table_markdown,
    levels_with_data,
    metrics_by_category,
    occluder_table_markdown,
    table1_markdown,
)
from .store import EvalError, prediction_files, read_json_object, read_predictions

__all__ = ["write_reports", "read_metrics", "combined_tables", "rotation_error_of"]

log = logging.getLogger(__name__)


def rotation_error_of(row: dict, path) -> float:
    """The row's rotation ``error`` (radians, in [0, pi]); EvalError naming the file and
    the id when it is missing or out of range. Shared by the reports and ``compare``."""
    error = row.get("error")
    if isinstance(error, bool) or not isinstance(error, (int, float)) or not 0 <= error <= math.pi + 1e-6:
        raise EvalError(
            f"{path}: prediction {row.get('id')!r} has no rotation 'error' in [0, pi] (got {error!r}); remove the line "
            "to solve it again"
        )
    return float(error)


def _check_row(row: dict, path: Path) -> None:
    """A prediction row that the metrics can count: ``category`` and ``split`` strings
    and a rotation error (:func:`rotation_error_of`); EvalError naming the file and the id if not."""
    if not (isinstance(row.get("category"), str) and isinstance(row.get("split"), str)):
        raise EvalError(
            f"{path}: prediction {row.get('id')!r} has no 'category' or 'split'; remove the line to solve it again"
        )
    rotation_error_of(row, path)


def write_reports(out_dir, model_name: str | None = None) -> tuple[Path, Path]:
    """Metrics of every prediction file in ``out_dir`` -> ``metrics.json`` and ``table.md``.

    Models: for each category's ``settings.json`` its ``model`` name; mode ``all`` gets
    " w/o subtype" appended. ``model_name`` overrides the names of all categories.
    """
    out_dir = Path(out_dir)
    rows_by_model: dict[str, list[dict]] = {}
    root = out_dir / "predictions"
    for cat_dir in sorted(p for p in root.iterdir() if p.is_dir()) if root.is_dir() else []:
        settings_file = cat_dir / "settings.json"
        name = model_name
        if name is None and settings_file.is_file():
            name = json.loads(settings_file.read_text(encoding="utf-8")).get("model")
        name = name or "NeMo"
        for file in prediction_files(cat_dir):
            if file.rank is not None:
                continue  # unmerged shards of a run in progress
            for row in read_predictions(file.path):
                _check_row(row, file.path)
                model = name if row.get("mode", "given") == "given" else f"{name} w/o subtype"
                rows_by_model.setdefault(model, []).append(row)
    metrics = {model: metrics_by_category(rows) for model, rows in rows_by_model.items()}
    as_json = {m: {s: {c: v.to_json() for c, v in cats.items()} for s, cats in by.items()} for m, by in metrics.items()}
    metrics_file = out_dir / "metrics.json"
    atomic_write_text(metrics_file, json.dumps(as_json, indent=2, sort_keys=True) + "\n")
    parts = [
        "# Pose estimation results\n",
        "Class means (weighted by image count); accuracies in percent, MedErr in degrees.\n",
    ]
    means = {m: {s: cats["mean"] for s, cats in by.items()} for m, by in metrics.items()}
    parts.append(table1_markdown(means, levels=levels_with_data(means)))
    parts += _occluder_section(means)
    partial = _partial_rows(metrics)
    if partial:  # a class mean over fewer categories is not comparable with the others
        log.warning(
            "%s: some rows average fewer categories than the folder holds: %s", out_dir / "table.md", "; ".join(partial)
        )
        parts.append(
            "\nThese cells average fewer categories than the folder holds:\n\n" + "".join(f"- {p}\n" for p in partial)
        )
    for model, by_split in metrics.items():
        for split, cats in by_split.items():
            parts.append(f"\n## {model}, {split}\n")
            parts.append(category_table_markdown(cats, split))
    table_file = out_dir / "table.md"
    atomic_write_text(table_file, "\n".join(parts))
    return metrics_file, table_file


def read_metrics(folder) -> dict[str, dict[str, dict[str, PoseMetrics]]]:
    """``<folder>/metrics.json`` (as :func:`write_reports` writes it) back as
    ``{model: {split: {category or "mean": PoseMetrics}}}``; EvalError naming the file
    and the entry when it is missing or malformed."""
    path = Path(folder) / "metrics.json"
    if not path.is_file():
        raise EvalError(f"{path}: no such file (an evaluate or baseline evaluate --out folder holds one)")
    data = read_json_object(path, "{model: {split: {category: metrics}}}")
    out = {}
    for model, by_split in data.items():
        if not isinstance(by_split, dict) or not all(isinstance(cats, dict) for cats in by_split.values()):
            raise EvalError(f"{path}: model {model!r}: expected {{split: {{category: metrics}}}}")
        try:
            out[model] = {
                split: {cat: PoseMetrics.from_json(m, f"{path}: {model} / {split} / {cat}") for cat, m in cats.items()}
                for split, cats in by_split.items()
            }
        except ValueError as err:
            raise EvalError(str(err)) from None
    return out


def combined_tables(folders: Sequence, *, by_category: str | None = None) -> str:
    """Markdown of several evaluation folders' models in one paper-style Table 1 (class
    means; the occlusion levels that some model has), a row per model in the order of
    ``folders``; a name that two folders share gets its folder's name added. With
    ``by_category`` (a metric: ``acc_pi_6``, ``acc_pi_18``, ``median_error_deg``) also a
    table per split with a column per category, as the paper reports ObjectNet3D."""
    unique = list({Path(f).resolve(): Path(f) for f in folders}.values())  # a folder given twice counts once
    read = [(folder, read_metrics(folder)) for folder in unique]
    taken = [name for _, by_model in read for name in by_model]
    labels = _distinguishing_labels([folder for folder, _ in read])
    models: dict[str, dict] = {}
    for folder, by_model in read:
        for name, by_split in by_model.items():
            models[f"{name} ({labels[folder]})" if taken.count(name) > 1 else name] = by_split
    if not models:
        raise EvalError(f"{', '.join(map(str, folders))}: the metrics files hold no model")
    means = {m: {s: cats["mean"] for s, cats in by.items() if "mean" in cats} for m, by in models.items()}
    parts = [
        "Class means (weighted by image count); accuracies in percent, MedErr in degrees.\n",
        table1_markdown(means, levels=levels_with_data(means)),
    ]
    parts += _occluder_section(means)
    partial = _partial_rows(models)
    if partial:
        parts.append(
            "\nThese cells average fewer categories than the tables hold:\n\n" + "".join(f"- {p}\n" for p in partial)
        )
    if by_category is not None:
        if by_category not in ("acc_pi_6", "acc_pi_18", "median_error_deg"):
            raise EvalError(f"by_category must be acc_pi_6, acc_pi_18 or median_error_deg; got {by_category!r}")
        for split in sorted({s for by in models.values() for s in by}):
            parts.append(f"\n{by_category} on {split}, per category:\n")
            in_split = {m: by[split] for m, by in models.items() if split in by}
            parts.append(category_columns_markdown(in_split, by_category))
    return "\n".join(parts)


def _occluder_section(means: dict) -> list[str]:
    """The occluder localisation table of the models that have it (``[]`` when none has)."""
    table = occluder_table_markdown(means)
    if not table:
        return []
    return [
        "\nOccluder localisation (percent; pixels of the predicted occluder map against the truly occluded part "
        "of the object, pooled over the images; the last: where the clutter model wins at the true pose):\n",
        table,
    ]


def _distinguishing_labels(folders: Sequence[Path]) -> dict[Path, str]:
    """Per folder the shortest tail of its path that no other folder shares
    (``seed1/eval/nemo`` and ``seed2/eval/nemo`` -> ``seed1/eval/nemo``, ...)."""
    parts = {f: Path(f).resolve().parts for f in folders}
    labels = {}
    for folder, mine in parts.items():
        for k in range(1, len(mine) + 1):
            if all(other[-k:] != mine[-k:] for f, other in parts.items() if f != folder):
                break
        labels[folder] = "/".join(mine[-k:])
    return labels


def _partial_rows(metrics: dict) -> list[str]:
    """Table 1's (model, level) cells whose class mean covers fewer categories than the
    folder holds (e.g. "w/o subtype" run on one category only), as readable lines."""
    every = sorted({c for by in metrics.values() for cats in by.values() for c in cats if c != "mean"})
    found = []
    for model, by_split in metrics.items():
        for level, split in LEVEL_SPLITS.items():
            cats = sorted(c for c, m in by_split.get(split, {}).items() if c != "mean" and m.count)
            if cats and cats != every:
                found.append(f"{model}, {level} ({split}): {', '.join(cats)} (of {', '.join(every)})")
    return found
