"""``nemopose baseline evaluate``: predictions of a trained classifier, and the tables.

The output folder has the layout of ``nemopose evaluate`` (:mod:`nemopose.eval.evaluate`)
and its metrics and tables are written by the same code
(:func:`nemopose.eval.evaluate.write_reports`, which uses :mod:`nemopose.eval.metrics`),
so NeMo and the baselines are measured identically::

    <out>/predictions/<category>/settings.json               model name, bins, decoding, checkpoint
    <out>/predictions/<category>/<split>.classify.jsonl      one JSON line per image
    <out>/predictions/<category>/<split>.classify.rank0.jsonl   appended while running
    <out>/metrics.json, <out>/table.md

A prediction line::

    {"id", "category", "split", "level", "method": "classification", "refine",
     "azimuth", "elevation", "theta", "bins", "confidence",
     "gt_azimuth", "gt_elevation", "gt_theta", "gt_bins", "error", "error_deg"}

(angles in radians in the ranges of :mod:`nemopose.geometry`; ``bins`` the arg-max bin of
(azimuth, elevation, theta), ``confidence`` their softmax probabilities; ``error`` the
geodesic rotation error). Lines carry no subtype ``mode`` (a classifier uses no mesh), so
the tables list them under the plain model name.

Resumable: lines are appended per batch (flush + fsync) and a rerun skips every image
whose id is already there; once a split is complete its lines are merged in dataset
order (:func:`nemopose.eval.evaluate.merge_shards`, atomic). Predictions made with other
settings (bins, decoding, checkpoint step) are never mixed into one folder.

One process; a forward pass per image is cheap next to NeMo's render-and-compare.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import torch

from ..eval.evaluate import (
    EvalError,
    append_rows,
    check_data,
    check_settings,
    merge_shards,
    open_splits,
    prediction_dir,
    read_predictions,
    refuse_foreign_predictions,
    write_reports,
)
from ..eval.metrics import pose_errors

__all__ = ["BaselineEvalSummary", "evaluate_baseline", "default_model_name", "PREDICTION_MODE"]

#: The ``<mode>`` part of the prediction file names.
PREDICTION_MODE = "classify"


@dataclass
class BaselineEvalSummary:
    """What one :func:`evaluate_baseline` call did."""

    solved: dict = field(default_factory=dict)  # "<category> <split>" -> images predicted now
    skipped: dict = field(default_factory=dict)  # "<category> <split>" -> images already done
    metrics_file: Path | None = None
    table_file: Path | None = None


def default_model_name(backbone: str, mode: str, refine: str = "none") -> str:
    """``Res50-Specific``, ``Res18-General``, ... (`` (soft)`` appended for soft decoding)."""
    depth = backbone.replace("resnet", "")
    return f"Res{depth}-{mode.capitalize()}" + (" (soft)" if refine == "soft" else "")


def _files(out_dir, category: str, split: str) -> tuple[Path, Path]:
    folder = prediction_dir(out_dir, category)
    return folder / f"{split}.{PREDICTION_MODE}.jsonl", folder / f"{split}.{PREDICTION_MODE}.rank0.jsonl"


@torch.no_grad()
def _predict(trained, images: torch.Tensor, category: str, refine: str, device):
    """Angles (3 x (B,) float64), arg-max bins (B, 3) and their probabilities (B, 3)."""
    logits = trained.model(trained.layout.apply(images, category).to(device))
    logits = {k: v.float().cpu() for k, v in logits.items()}
    angles = trained.bins.decode(logits, refine)
    bins = torch.stack([logits[n].argmax(1) for n in trained.bins.NAMES], dim=1)
    conf = torch.stack([torch.softmax(logits[n], 1).max(1).values for n in trained.bins.NAMES], dim=1)
    return angles, bins, conf


def _rows(batch: dict, angles, bins, conf, trained, category: str, split: str, refine: str) -> list[dict]:
    gt = (batch["azimuth"].double(), batch["elevation"].double(), batch["theta"].double())
    errors = pose_errors(angles, gt)
    gt_bins = trained.bins.labels(*gt)
    rows = []
    for b in range(len(batch["id"])):
        error = float(errors[b])
        rows.append(
            {
                "id": batch["id"][b],
                "category": category,
                "split": split,
                "level": int(batch["level"][b]),
                "method": "classification",
                "refine": refine,
                "azimuth": float(angles[0][b]),
                "elevation": float(angles[1][b]),
                "theta": float(angles[2][b]),
                "bins": [int(v) for v in bins[b]],
                "confidence": [float(v) for v in conf[b]],
                "gt_azimuth": float(gt[0][b]),
                "gt_elevation": float(gt[1][b]),
                "gt_theta": float(gt[2][b]),
                "gt_bins": [int(v) for v in gt_bins[b]],
                "error": error,
                "error_deg": math.degrees(error),
            }
        )
    return rows


def evaluate_baseline(
    checkpoint,
    data_root,
    out_dir,
    *,
    splits: Sequence[str] = ("test", "test_L1", "test_L2", "test_L3"),
    categories: Sequence[str] | None = None,
    refine: str = "none",
    batch_size: int = 32,
    num_workers: int = 2,
    device: str = "auto",
    model_name: str | None = None,
    progress: bool = True,
) -> BaselineEvalSummary:
    """Predict poses with trained baselines on splits of a prepared dataset.

    Args:
        checkpoint: a checkpoint file, a run folder (its latest checkpoint), or a
            ``baseline train --out`` folder (every run in it: all specific networks, or
            the general one) (:func:`~nemopose.baseline.checkpoint.find_runs`).
        data_root: the prepared dataset.
        out_dir: where predictions, ``metrics.json`` and ``table.md`` go.
        splits: splits to evaluate for every category.
        categories: restrict to these categories (default: every category of the
            checkpoints); a named category no checkpoint knows is an error.
        refine: ``'none'`` (bin centres) or ``'soft'`` (soft-argmax within the bin).
        model_name: name in the tables (default :func:`default_model_name`).
    Raises:
        EvalError, CheckpointError, PreparedFormatError: the message names the file/field.
    """
    from torch.utils.data import DataLoader, Subset

    from ..data import collate
    from ..engine.checkpoint import weights_sha256
    from ..engine.distributed import resolve_device
    from .binning import REFINE_MODES
    from .checkpoint import find_runs, load_baseline

    if refine not in REFINE_MODES:
        raise EvalError(f"refine must be one of {list(REFINE_MODES)}; got {refine!r}")
    dev = resolve_device(device)
    out_dir = Path(out_dir)
    runs = [load_baseline(path, dev) for path in find_runs(checkpoint)]
    owner: dict[str, object] = {}
    for trained in runs:
        for cat in trained.categories:
            if cat in owner:
                raise EvalError(f"category {cat!r} is covered by two checkpoints: {owner[cat].path} and {trained.path}")
            owner[cat] = trained
    wanted = list(categories) if categories else sorted(owner)
    unknown = [c for c in wanted if c not in owner]
    if unknown:
        raise EvalError(f"no checkpoint under {checkpoint} knows category {unknown[0]!r} (known: {sorted(owner)})")

    # every category's splits open (and their folders are checked) before any is evaluated
    plans = []
    for category in wanted:
        trained = owner[category]
        cfg = trained.config
        settings = dict(
            model=model_name or default_model_name(cfg.backbone, trained.mode, refine),
            method="classification",
            mode=trained.mode,
            backbone=cfg.backbone,
            bins=trained.bins.to_json(),
            layout=trained.layout.to_json(),
            refine=refine,
            checkpoint=str(trained.path),
            checkpoint_step=trained.step,
            weights_sha256=weights_sha256(trained.model),  # a retrained run at the same step differs
            device=dev.type,  # CPU and CUDA round differently: their predictions are not mixed
        )
        datasets = open_splits(data_root, category, splits, trained.layout.crop_sizes[category], f" of {category!r}")
        check_settings(out_dir, category, settings)
        check_data(out_dir, category, datasets)
        plans.append((category, trained, datasets))

    summary = BaselineEvalSummary()
    for category, trained, datasets in plans:
        for split, dataset in zip(splits, datasets):
            merged, shard = _files(out_dir, category, split)
            done = {r["id"] for r in read_predictions(merged)} | {r["id"] for r in read_predictions(shard)}
            ids = [r.id for r in dataset.records]
            refuse_foreign_predictions(done, ids, merged, dataset.records_file)
            todo = [i for i, rid in enumerate(ids) if rid not in done]
            key = f"{category} {split}"
            summary.skipped[key], summary.solved[key] = len(ids) - len(todo), 0
            if todo:
                loader = DataLoader(
                    Subset(dataset, todo), batch_size=batch_size, shuffle=False, num_workers=num_workers, collate_fn=collate,
                    pin_memory=dev.type == "cuda",
                )
                bar = None
                if progress:
                    from tqdm import tqdm

                    bar = tqdm(total=len(todo), desc=f"{category} {split}", unit="img")
                for batch in loader:
                    angles, bins, conf = _predict(trained, batch["image"], category, refine, dev)
                    rows = _rows(batch, angles, bins, conf, trained, category, split, refine)
                    append_rows(shard, rows)
                    summary.solved[key] += len(rows)
                    if bar is not None:
                        bar.update(len(rows))
                if bar is not None:
                    bar.close()
            merge_shards(out_dir, category, split, PREDICTION_MODE, ids)
    summary.metrics_file, summary.table_file = write_reports(out_dir)
    return summary
