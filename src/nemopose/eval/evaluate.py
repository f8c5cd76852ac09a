"""``nemopose evaluate``: poses for the test splits of a prepared dataset, and the tables.

Layout of an output folder (several categories may share one; each category's
checkpoint is evaluated by its own call)::

    <out>/predictions/<category>/settings.json          pose settings + checkpoint they came from
    <out>/predictions/<category>/data.json              per split: the records file they were made from
    <out>/predictions/<category>/<split>.<mode>.jsonl   one JSON line per image (see below)
    <out>/predictions/<category>/<split>.<mode>.rank<r>.jsonl   shard files while running
    <out>/metrics.json      {model: {split: {category: metrics, "mean": class mean}}}
    <out>/table.md          the paper's Table 1 (class means) + per-category tables

``mode`` is ``given`` (the ground-truth subtype, the paper's setting) or ``all``
("w/o subtype": every subtype's mesh, the lowest loss wins); they are reported as two
models, ``<name>`` and ``<name> w/o subtype``.

Resumable: predictions are appended per finished batch (flush + fsync), and a rerun
skips every image whose id is already in the split's prediction or shard files, provided
the split's records are the ones the folder's predictions were made from (``data.json``;
otherwise it is refused: use another ``--out``). Under
``torchrun`` image ``i`` of a split goes to rank ``i % world_size``; each rank appends to
its own shard file, and rank 0 merges the shards (in dataset order, atomically) once all
ranks are done, then writes the metrics and tables from every prediction file in
``<out>``.

A prediction line holds the predicted pose, the ground truth and the rotation error::

    {"id", "category", "split", "level", "mode", "azimuth", "elevation", "theta",
     "distance", "principal", "subtype", "loss", "init_loss", "init_index", "subtype_loss",
     "occluded_fraction", "gt_azimuth", "gt_elevation", "gt_theta", "gt_distance",
     "gt_subtype", "error", "error_deg"}

(angles in radians, ``subtype`` 0-based; ``error`` is the geodesic rotation error;
every field: ``docs/outputs.md``).
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

import torch

from ..data.format import PreparedFormatError, atomic_write_text, open_for_append
from ..settings import first_difference
from .metrics import (
    LEVEL_SPLITS,
    PoseMetrics,
    category_columns_markdown,
    category_table_markdown,
    levels_with_data,
    metrics_by_category,
    pose_errors,
    table1_markdown,
)

__all__ = [
    "EvalError",
    "EvalSummary",
    "SUBTYPE_MODES",
    "evaluate",
    "shard_indices",
    "read_predictions",
    "merge_shards",
    "write_reports",
    "default_model_name",
    "build_solver",
]

log = logging.getLogger(__name__)

#: ``--subtype`` choices -> the prediction modes they run.
SUBTYPE_MODES = {"given": ("given",), "all": ("all",), "both": ("given", "all")}
_MODEL_NAMES = {"multi_cuboid": "NeMo-MultiCuboid", "single_cuboid": "NeMo-SingleCuboid", "cad": "NeMo"}


class EvalError(ValueError):
    """Evaluation inputs or outputs are inconsistent; the message names the file or field."""


@dataclass
class EvalSummary:
    """What one ``evaluate`` call did: over all processes of a torchrun group, over this
    process's shard with explicit ``rank`` / ``world_size``."""

    category: str
    solved: dict = field(default_factory=dict)  # "<split>.<mode>" -> images solved now
    skipped: dict = field(default_factory=dict)  # "<split>.<mode>" -> images already done
    metrics_file: Path | None = None
    table_file: Path | None = None
    rank: int = 0


def default_model_name(mesh_type: str) -> str:
    return _MODEL_NAMES.get(mesh_type, f"NeMo-{mesh_type}")


def shard_indices(n: int, rank: int, world_size: int) -> list[int]:
    """The dataset rows one process handles: ``i % world_size == rank``."""
    if world_size < 1 or not 0 <= rank < world_size:
        raise ValueError(f"expected 0 <= rank < world_size; got rank {rank}, world_size {world_size}")
    return list(range(rank, n, world_size))


# -- prediction files ------------------------------------------------------------------------


def prediction_dir(out_dir, category: str) -> Path:
    """``<out>/predictions/<category>``: prediction files and ``settings.json``."""
    return Path(out_dir) / "predictions" / category


@dataclass(frozen=True)
class PredictionFile:
    """What a prediction file's name says: ``<split>.<mode>.jsonl`` (merged) or
    ``<split>.<mode>.rank<r>.jsonl`` (rank ``r``'s shard, while a run is unfinished)."""

    path: Path
    split: str
    mode: str
    rank: int | None  # None: the merged file


def prediction_files(folder) -> list[PredictionFile]:
    """The prediction files of a category folder, sorted by name (other files ignored)."""
    folder = Path(folder)
    found = []
    for path in sorted(folder.glob("*.jsonl")) if folder.is_dir() else []:
        # read from the right: a split's name may hold dots itself
        head, _, last = path.name[: -len(".jsonl")].rpartition(".")
        rank = None
        if re.fullmatch(r"rank[0-9]+", last, flags=re.ASCII) and "." in head:
            rank = int(last[4:])
            head, _, last = head.rpartition(".")
        if head and last:
            found.append(PredictionFile(path, head, last, rank))
    return found


def _merged_file(out_dir, category, split, mode) -> Path:
    return prediction_dir(out_dir, category) / f"{split}.{mode}.jsonl"


def _shard_file(out_dir, category, split, mode, rank) -> Path:
    return prediction_dir(out_dir, category) / f"{split}.{mode}.rank{rank}.jsonl"


def _shard_files(out_dir, category, split, mode) -> list[Path]:
    return [f.path for f in prediction_files(prediction_dir(out_dir, category))
            if (f.split, f.mode) == (split, mode) and f.rank is not None]


def read_predictions(path, key: str = "id") -> list[dict]:
    """The JSON lines of a prediction file ([] when it does not exist); every line must
    hold the field ``key`` (``id`` for dataset predictions, ``file`` for ``infer``'s).

    A torn last line (a run killed while writing) is ignored; any other malformed line
    raises :class:`EvalError` naming the file and the line.
    """
    path = Path(path)
    if not path.is_file():
        return []
    lines = path.read_bytes().split(b"\n")
    rows = []
    for number, raw in enumerate(lines, start=1):
        try:
            text = raw.decode("utf-8")
            if not text.strip():
                continue
            row = json.loads(text)
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            if number == len(lines):  # the last line has no newline: torn write
                log.warning("%s: ignoring a torn last line", path)
                continue
            what = "UTF-8 text" if isinstance(err, UnicodeDecodeError) else "valid JSON"
            raise EvalError(f"{path}: line {number} is not {what} ({getattr(err, 'msg', None) or err.reason})") from err
        if not isinstance(row, dict) or key not in row:
            raise EvalError(f"{path}: line {number} is not a prediction (field {key!r} missing)")
        rows.append(row)
    return rows


def _done_ids(out_dir, category, split, mode) -> set[str]:
    done = {r["id"] for r in read_predictions(_merged_file(out_dir, category, split, mode))}
    for shard in _shard_files(out_dir, category, split, mode):
        done |= {r["id"] for r in read_predictions(shard)}
    return done


def append_rows(path: Path, rows: Sequence[dict]) -> None:
    """Append prediction lines durably (flush + fsync: a killed run keeps what it wrote)."""
    with open_for_append(path) as f:
        for row in rows:
            f.write(json.dumps(row, sort_keys=True) + "\n")
        f.flush()
        os.fsync(f.fileno())


def merge_shards(out_dir, category: str, split: str, mode: str, order: Sequence[str] | None = None) -> Path:
    """Fold the shard files of a split into its prediction file (atomically), in ``order``
    (dataset ids; others after them), one row per id; the shard files are removed."""
    merged = _merged_file(out_dir, category, split, mode)
    shards = _shard_files(out_dir, category, split, mode)
    rows: dict[str, dict] = {}
    for path in [merged] + shards:
        for row in read_predictions(path):
            rows.setdefault(row["id"], row)
    rank_of = {rid: n for n, rid in enumerate(order or [])}
    ordered = sorted(rows.values(), key=lambda r: (rank_of.get(r["id"], len(rank_of)), r["id"]))
    merged.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(merged, "".join(json.dumps(r, sort_keys=True) + "\n" for r in ordered))
    for path in shards:
        path.unlink(missing_ok=True)
    return merged


def pose_settings_json(solver) -> dict:
    """What changes a :class:`~nemopose.pose.PoseSolver`'s predictions, as JSON values: its
    config's fields but the batch size, and where it computes (``device``: "cpu" or
    "cuda"; ``backend``: "numba", float64 CPU kernels, or "torch", a float32 loop). The
    backends' poses differ by up to about 1e-3 rad, so one folder must not mix them."""
    config = solver.config
    settings = {k: v for k, v in asdict(config).items() if k not in ("batch_size", "backend")}
    settings["betas"] = list(config.betas)
    settings["device"], settings["backend"] = solver.device.type, solver.backend
    return settings


def _read_json_object(path: Path, what: str) -> dict:
    """The JSON object in ``path``; EvalError naming the file when it is not one (``what``:
    what the object holds, for the message)."""
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise EvalError(f"{path}: not valid JSON ({getattr(err, 'msg', None) or err})") from err
    if not isinstance(value, dict):
        raise EvalError(f"{path}: expected a JSON object of {what}; got {type(value).__name__}")
    return value


def _holds_predictions(folder: Path, split: str | None = None) -> bool:
    """Whether ``folder`` has a non-empty prediction file (merged or a shard), of
    ``split`` or of any split."""

    def non_empty(path: Path) -> bool:
        try:
            return path.stat().st_size > 0
        except FileNotFoundError:  # a shard merged away meanwhile: its rows are in the merged file
            return False

    return any(non_empty(f.path) for f in prediction_files(folder) if split is None or f.split == split)


def check_settings(out_dir, category: str, settings: dict, *, in_use: bool | None = None) -> None:
    """Refuse to mix predictions made with different settings in one folder.

    Everything that changes a prediction must match the folder's ``settings.json`` (a
    field there and not here, or here and not there, counts as a change); the model
    name (cosmetic) and the checkpoint's file path may change, and are then updated.
    A folder without predictions yet (a run that failed before its first) takes the new
    settings, unless ``in_use`` says the settings on file hold anyway (None: whether the
    folder has predictions). Shared by ``nemopose evaluate`` and ``nemopose baseline evaluate``.
    """
    folder = prediction_dir(out_dir, category)
    holds = _holds_predictions(folder)
    if holds and not (folder / "settings.json").is_file():
        raise EvalError(
            f"{folder} holds predictions but no settings.json, so what made them is unknown; use another --out, or "
            "delete the predictions to make them again"
        )
    _check_other_categories(out_dir, category, settings)  # first: a refusal must leave nothing written
    check_settings_file(folder / "settings.json", settings, in_use=holds if in_use is None else in_use)


# What may differ between the categories of one folder: their own checkpoints (and, for the
# specific baseline, crop layouts) and where each was evaluated; all else is one model's setting.
_PER_CATEGORY_SETTINGS = ("checkpoint", "checkpoint_step", "weights_sha256", "layout", "device", "pose.device", "pose.backend")


def _check_other_categories(out_dir, category: str, settings: dict) -> None:
    """Refuse settings that differ from those of the folder's other categories (a solver
    setting, the mesh type, ...): the tables average every category of a model into one
    row, which must not mix, e.g., an ablation into the main results. Another model name
    only warns (it gives the category a row of its own), so that a folder can be renamed
    one category at a time."""
    def comparable(values: dict) -> dict:
        values = json.loads(json.dumps(values))
        for name in _PER_CATEGORY_SETTINGS:
            outer, _, inner = name.partition(".")
            holder = values.get(outer) if inner else values
            if isinstance(holder, dict):
                holder.pop(inner or outer, None)
        values.pop("model", None)
        return values

    mine = comparable(settings)
    root = Path(out_dir) / "predictions"
    for folder in sorted(p for p in root.iterdir() if p.is_dir() and p.name != category) if root.is_dir() else []:
        path = folder / "settings.json"
        if not (path.is_file() and _holds_predictions(folder)):
            continue
        theirs = _read_json_object(path, "settings")
        changed = first_difference(comparable(theirs), mine)
        if changed:
            name, there, now = changed
            raise EvalError(
                f"{path}: this folder's {folder.name} predictions were made with other settings (field {name!r}: "
                f"{there!r} there, {now!r} now for {category}); the tables would average both into one row: use "
                "another --out for these settings"
            )
        if theirs.get("model") != settings.get("model"):
            log.warning("%s: this folder's %s predictions are named %r, these of %s %r: the tables give them separate rows",
                        path, folder.name, theirs.get("model"), category, settings.get("model"))


# Settings fields that a later nemopose added: a file written before lacks them
# ((outer, inner): settings[outer][inner]; outer None: a top-level field).
_ADDED_SETTINGS = (("pose", "device"), ("pose", "backend"), (None, "device"), (None, "weights_sha256"))


def _upgrade_settings(path: Path, old: dict, settings: dict) -> bool:
    """Fill the fields of :data:`_ADDED_SETTINGS` that ``old`` (read from ``path``)
    lacks with this run's values, so that an older folder still resumes; says so."""
    filled = []
    for outer, inner in _ADDED_SETTINGS:
        there, here = (old, settings) if outer is None else (old.get(outer), settings.get(outer))
        if isinstance(there, dict) and isinstance(here, dict) and inner not in there and inner in here:
            there[inner] = here[inner]
            filled.append(f"{inner if outer is None else outer + '.' + inner} {here[inner]!r}")
    if filled:
        log.warning("%s was written by an older nemopose that did not record %s; taking them to be this run's (%s)",
                    path, " and ".join(f.split(" ")[0] for f in filled), ", ".join(filled))
    return bool(filled)


def check_settings_file(
    path: Path, settings: dict, cosmetic: Sequence[str] = ("model", "checkpoint"), in_use: bool = True
) -> None:
    """:func:`check_settings` against the settings file ``path`` (written when missing);
    ``in_use``: whether results made with it exist (otherwise it is simply replaced)."""
    path, settings = Path(path), json.loads(json.dumps(settings))  # compared as read back
    if path.is_file() and in_use:
        old = _read_json_object(path, "settings")
        kind = lambda d: d.get("method", "render-and-compare (NeMo)" if "mesh_type" in d else None)  # noqa: E731
        if None not in (kind(old), kind(settings)) and kind(old) != kind(settings):
            raise EvalError(
                f"{path}: this folder holds predictions of another kind of model ({kind(old)}, not {kind(settings)}); "
                "use another --out"
            )
        upgraded = _upgrade_settings(path, old, settings)
        changed = first_difference({k: v for k, v in old.items() if k not in cosmetic},
                                    {k: v for k, v in settings.items() if k not in cosmetic})
        if changed:
            name, there, now = changed
            raise EvalError(
                f"{path}: the predictions in this folder were made with other settings "
                f"(field {name!r}: {there!r} there, {now!r} now); use another --out"
            )
        if all(old.get(k) == settings.get(k) for k in cosmetic) and not upgraded:
            return
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(settings, indent=2, sort_keys=True) + "\n")


def open_splits(data_root, category: str, splits: Sequence[str], crop_size, trained_on: str = "") -> list:
    """Every split's :class:`~nemopose.data.PreparedDataset`, all opened before any is
    evaluated, so that a misspelt split or a crop-size mismatch stops the run at once.

    ``crop_size`` (H, W) is the model's; ``trained_on`` ends the mismatch message (for
    example ``" of 'car'"``)."""
    from ..data import PreparedDataset

    if not splits:
        raise EvalError("no split to evaluate")
    datasets = []
    for split in splits:
        try:
            dataset = PreparedDataset(data_root, category, split, mesh_type=None)
        except PreparedFormatError as err:
            raise EvalError(str(err)) from err
        if tuple(dataset.image_size) != tuple(crop_size):
            raise EvalError(
                f"{dataset.records_file}: crops are {dataset.image_size[0]}x{dataset.image_size[1]} but the model "
                f"was trained on {crop_size[0]}x{crop_size[1]} crops{trained_on}"
            )
        if len(dataset) == 0:  # its table cells stay "-"
            log.warning("%s holds no records: split %s of %s has nothing to evaluate (see the preparation's summary)",
                        dataset.records_file, split, category)
        datasets.append(dataset)
    return datasets


def check_data(out_dir, category: str, datasets: Sequence, *, in_use: bool | None = None) -> None:
    """Refuse to mix predictions made on different data in one folder.

    ``<out>/predictions/<category>/data.json`` keeps, per split, the records file and its
    sha256 (:meth:`~nemopose.data.PreparedDataset.records_digest`). A split evaluated
    before must have the same records, since a rerun resumes by image id and ids recur
    across datasets; a new split, or one without predictions yet, is (re)written (``in_use``
    as in :func:`check_settings`). Shared by both ``evaluate`` commands."""
    folder = prediction_dir(out_dir, category)
    path = folder / "data.json"
    old = {}
    if path.is_file():
        old = _read_json_object(path, "splits")
    merged = dict(old)
    for dataset in datasets:
        entry = {"records": str(Path(dataset.records_file).resolve()), "sha256": dataset.records_digest()}
        before = old.get(dataset.split)
        # an entry without predictions (a run that failed before its first) is replaced
        held = _holds_predictions(folder, dataset.split) if in_use is None else in_use
        if isinstance(before, dict) and before.get("sha256") != entry["sha256"] and held:
            same_file = before.get("records") == entry["records"]
            raise EvalError(
                f"{path}: the {dataset.split!r} predictions in this folder were made from "
                + (f"another version of {dataset.records_file} (it changed since: its sha256 differs)" if same_file
                   else f"other records ({before.get('records')}) than {dataset.records_file}")
                + "; use another --out"
            )
        merged[dataset.split] = entry
    if merged != old:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, json.dumps(merged, indent=2, sort_keys=True) + "\n")


# -- reports ---------------------------------------------------------------------------------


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
        raise EvalError(f"{path}: prediction {row.get('id')!r} has no 'category' or 'split'; remove the line to solve it again")
    rotation_error_of(row, path)


def refuse_foreign_predictions(done: set, ids, predictions, records_file) -> None:
    """EvalError when the predictions file(s) ``predictions`` hold ids (``done``) that the
    split's records do not have: they would be counted in its metrics. Shared by NeMo's
    and the baseline's evaluation."""
    foreign = sorted(set(done) - set(ids))
    if foreign:
        raise EvalError(
            f"{predictions} (or its shards) holds predictions of ids that {records_file} does not have (first: "
            f"{foreign[0]!r}); remove those lines or use another --out"
        )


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
    parts = ["# Pose estimation results\n", "Class means (weighted by image count); accuracies in percent, MedErr in degrees.\n"]
    means = {m: {s: cats["mean"] for s, cats in by.items()} for m, by in metrics.items()}
    parts.append(table1_markdown(means, levels=levels_with_data(means)))
    partial = _partial_rows(metrics)
    if partial:  # a class mean over fewer categories is not comparable with the others
        log.warning("%s: some rows average fewer categories than the folder holds: %s", out_dir / "table.md", "; ".join(partial))
        parts.append("\nThese cells average fewer categories than the folder holds:\n\n" + "".join(f"- {p}\n" for p in partial))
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
    data = _read_json_object(path, "{model: {split: {category: metrics}}}")
    out = {}
    for model, by_split in data.items():
        if not isinstance(by_split, dict) or not all(isinstance(cats, dict) for cats in by_split.values()):
            raise EvalError(f"{path}: model {model!r}: expected {{split: {{category: metrics}}}}")
        try:
            out[model] = {split: {cat: PoseMetrics.from_json(m, f"{path}: {model} / {split} / {cat}") for cat, m in cats.items()}
                          for split, cats in by_split.items()}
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
    parts = ["Class means (weighted by image count); accuracies in percent, MedErr in degrees.\n",
             table1_markdown(means, levels=levels_with_data(means))]
    partial = _partial_rows(models)
    if partial:
        parts.append("\nThese cells average fewer categories than the tables hold:\n\n" + "".join(f"- {p}\n" for p in partial))
    if by_category is not None:
        if by_category not in ("acc_pi_6", "acc_pi_18", "median_error_deg"):
            raise EvalError(f"by_category must be acc_pi_6, acc_pi_18 or median_error_deg; got {by_category!r}")
        for split in sorted({s for by in models.values() for s in by}):
            parts.append(f"\n{by_category} on {split}, per category:\n")
            parts.append(category_columns_markdown({m: by[split] for m, by in models.items() if split in by}, by_category))
    return "\n".join(parts)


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


# -- the run -----------------------------------------------------------------------------------


def build_solver(trained, pose_config, device, clutter_centers: int = 1):
    """A :class:`~nemopose.pose.PoseSolver` for a :class:`~nemopose.engine.checkpoint.TrainedNeMo`."""
    from ..pose import PoseSolver

    bank = trained.mesh_model
    banks = [bank.vertex_bank(s) for s in range(bank.num_subtypes)]
    clutter = bank.clutter_centers(clutter_centers) if pose_config.clutter else None
    return PoseSolver(trained.meshes, banks, clutter, pose_config, category=trained.category, device=device)


def _gt_subtype(cad_index: torch.Tensor, mesh_type: str, num_meshes: int, where: str) -> torch.Tensor:
    if mesh_type == "single_cuboid" or num_meshes == 1:
        return torch.zeros_like(cad_index)
    subtype = cad_index - 1
    if int(subtype.max()) >= num_meshes:
        raise EvalError(f"{where}: cad_index {int(cad_index.max())} but the checkpoint has {num_meshes} {mesh_type} meshes (field 'cad_index')")
    return subtype


def _rows(batch: dict, result, split: str, mode: str, category: str, gt_subtype: torch.Tensor) -> list[dict]:
    pred = (result.azimuth, result.elevation, result.theta)
    gt = (batch["azimuth"].double(), batch["elevation"].double(), batch["theta"].double())
    errors = pose_errors(pred, gt)
    rows = []
    for b, rec in enumerate(result.records()):
        error = float(errors[b])
        row = dict(id=batch["id"][b], category=category, split=split, level=int(batch["level"][b]), mode=mode, **rec)
        row.update(
            gt_azimuth=float(gt[0][b]), gt_elevation=float(gt[1][b]), gt_theta=float(gt[2][b]),
            gt_distance=float(batch["distance"][b]), gt_subtype=int(gt_subtype[b]), error=error, error_deg=math.degrees(error),
        )
        rows.append(row)
    return rows


def evaluate(
    checkpoint,
    data_root,
    out_dir,
    *,
    splits: Sequence[str] = ("test", "test_L1", "test_L2", "test_L3"),
    pose_config=None,
    subtype: str = "given",
    clutter_centers: int = 1,
    batch_size: int = 32,
    num_workers: int = 2,
    device: str = "auto",
    model_name: str | None = None,
    rank: int | None = None,
    world_size: int | None = None,
    progress: bool = True,
) -> EvalSummary:
    """Evaluate a trained model on splits of a prepared dataset (see the module doc).

    Args:
        checkpoint: a checkpoint file, a training run directory (its latest checkpoint), or
            an already loaded :class:`~nemopose.engine.checkpoint.TrainedNeMo` (on ``device``).
        data_root: the prepared dataset (holding ``manifest.json``).
        out_dir: where predictions, metrics and tables go (created when missing).
        splits: splits of the model's category to evaluate.
        pose_config: :class:`~nemopose.pose.PoseConfig` (default: the published settings).
        subtype: "given", "all" (w/o subtype) or "both".
        clutter_centers: clutter vectors (1: the normalised mean of the clutter bank).
        batch_size: images per feature-extraction and solver batch.
        device: "auto", "cpu" or "cuda".
        rank, world_size: this process's shard; None: from torchrun's environment (one
            process when unset). With explicit values no process group is used, and the
            merge and reports happen only when ``world_size`` is 1 (call
            :func:`merge_shards` / :func:`write_reports` yourself otherwise).
    """
    from torch.utils.data import DataLoader, Subset

    from ..data import collate
    from ..engine.checkpoint import TrainedNeMo, load_for_inference, weights_sha256
    from ..engine.distributed import all_reduce_sum, init_distributed, on_every_rank, on_main, resolve_device, shutdown_distributed
    from ..pose import PoseConfig

    if subtype not in SUBTYPE_MODES:
        raise EvalError(f"subtype must be one of {sorted(SUBTYPE_MODES)}; got {subtype!r}")
    pose_config = pose_config or PoseConfig()
    ctx = None
    if rank is None or world_size is None:
        ctx = init_distributed(device)
        rank, world_size, dev = ctx.rank, ctx.world_size, ctx.device
        use_group = ctx.world_size > 1
    else:
        dev = resolve_device(device, rank)  # manual shards on one machine: one GPU each, round robin
        use_group = False
    out_dir = Path(out_dir)
    try:

        def in_group(fn, *args):
            """``fn(*args)`` on every rank (no collectives inside); in a group, when it
            raises on any rank, every rank stops instead of waiting for that one."""
            return on_every_rank(lambda: fn(*args)) if use_group else fn(*args)

        def on_rank0(fn, *args):
            """``fn(*args)`` on rank 0 alone; in a group every rank stops when it raises."""
            if use_group:
                return on_main(lambda: fn(*args))
            return fn(*args) if rank == 0 else None

        def load():
            trained = checkpoint if isinstance(checkpoint, TrainedNeMo) else load_for_inference(checkpoint, dev)
            solver = build_solver(trained, pose_config, dev, clutter_centers)
            return trained, solver, open_splits(data_root, trained.category, splits, trained.crop_size)

        trained, solver, datasets = in_group(load)
        category = trained.category
        settings = dict(
            model=model_name or default_model_name(trained.mesh_type),
            mesh_type=trained.mesh_type,
            pose=pose_settings_json(solver),
            clutter_centers=clutter_centers,
            checkpoint=str(trained.path),
            checkpoint_step=trained.step,
            weights_sha256=weights_sha256(trained.extractor, trained.mesh_model),  # a retrained run at the same step differs
        )
        modes = SUBTYPE_MODES[subtype]

        # Manual shards start on their own: one that has not appended yet must not let
        # another with a typo in its settings take the folder over, so for them the
        # settings on file always hold.
        strict = True if not use_group and world_size > 1 else None

        def check_out_dir():
            check_settings(out_dir, category, settings, in_use=strict)
            check_data(out_dir, category, datasets, in_use=strict)

        if use_group:
            on_main(check_out_dir)  # the others wait, and stop when it refuses
        else:
            check_out_dir()  # manual shards run on their own: each process checks the folder
        summary = EvalSummary(category=category, rank=rank)

        def solve_shard(split, dataset, todo, done):
            """Solve this process's unfinished images ``todo`` of ``split``, appending
            rows to its shard file."""
            if not todo:
                return
            loader = DataLoader(
                Subset(dataset, todo), batch_size=batch_size, shuffle=False, num_workers=num_workers, collate_fn=collate,
                pin_memory=dev.type == "cuda",
            )
            bar = None
            if progress:
                from tqdm import tqdm

                bar = tqdm(total=len(todo), desc=f"{category} {split}", unit="img", disable=rank != 0)
            for batch in loader:
                with torch.no_grad():
                    features = trained.extractor(batch["image"].to(dev, non_blocking=True))
                gt_sub = _gt_subtype(batch["cad_index"], trained.mesh_type, len(trained.meshes), str(dataset.records_file))
                for mode in modes:
                    keep = [b for b, rid in enumerate(batch["id"]) if rid not in done[mode]]
                    if not keep:
                        continue
                    sel = torch.tensor(keep)
                    result = solver.solve(
                        features[sel.to(features.device)],
                        batch["principal"][sel],
                        batch["focal"][sel],
                        batch["viewport"][sel],
                        subtype=gt_sub[sel] if mode == "given" else None,
                    )
                    part = {k: (v[sel] if isinstance(v, torch.Tensor) else [v[b] for b in keep]) for k, v in batch.items()}
                    rows = _rows(part, result, split, mode, category, gt_sub[sel])
                    append_rows(_shard_file(out_dir, category, split, mode, rank), rows)
                    summary.solved[f"{split}.{mode}"] += len(rows)
                if bar is not None:
                    bar.update(len(batch["id"]))
            if bar is not None:
                bar.close()

        def merge_split(split, ids):
            for mode in modes:
                merge_shards(out_dir, category, split, mode, ids)

        merges_here = use_group or world_size == 1  # manual shards are merged by the caller
        for split, dataset in zip(splits, datasets):
            ids = [r.id for r in dataset.records]
            mine = shard_indices(len(dataset), rank, world_size)
            done = {mode: _done_ids(out_dir, category, split, mode) for mode in modes}
            for mode in modes:
                refuse_foreign_predictions(done[mode], ids, _merged_file(out_dir, category, split, mode), dataset.records_file)
            todo = [i for i in mine if any(ids[i] not in done[mode] for mode in modes)]
            for mode in modes:
                summary.skipped[f"{split}.{mode}"] = sum(ids[i] in done[mode] for i in mine)
                summary.solved[f"{split}.{mode}"] = 0
            # on every rank, even one with nothing to do: in a group it is also the barrier
            # before rank 0 merges the shards
            in_group(solve_shard, split, dataset, todo, done)
            if merges_here:
                on_rank0(merge_split, split, ids)
        if merges_here:
            reports = on_rank0(write_reports, out_dir)
            if rank == 0:
                summary.metrics_file, summary.table_file = reports
        if use_group:
            keys = sorted(summary.solved)
            mine = torch.tensor([[summary.solved[k], summary.skipped[k]] for k in keys], dtype=torch.int64, device=dev)
            counts = all_reduce_sum(mine)  # on the group's device: NCCL reduces CUDA tensors only
            for key, (solved, skipped) in zip(keys, counts.tolist()):
                summary.solved[key], summary.skipped[key] = solved, skipped
        return summary
    finally:
        if ctx is not None:
            shutdown_distributed(ctx)
