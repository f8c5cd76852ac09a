"""``nemopose baseline evaluate``: predictions of a trained classifier, and the tables.

The output folder is a prediction store like ``nemopose evaluate``'s
(:mod:`nemopose.eval.store`: the same files, checks, resume and merge), and its metrics
and tables are written by the same code (:func:`nemopose.eval.reports.write_reports`,
which uses :mod:`nemopose.eval.metrics`), so NeMo and the baselines are measured
identically::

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
order (:meth:`nemopose.eval.store.PredictionFolder.merge`, atomic). Predictions made with other
settings (bins, decoding, checkpoint step) are never mixed into one folder.

One process; a forward pass per image is cheap next to NeMo's render-and-compare.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Sequence

import torch

from ..eval.metrics import pose_errors
from ..eval.reports import write_reports
from ..eval.store import EvalError, PredictionFolder, PredictionLoop, lock_out_dir, open_splits

__all__ = ["BaselineEvalSummary", "evaluate_baseline", "default_model_name", "PREDICTION_MODE"]

#: The ``<mode>`` part of the prediction file names (StarMap's: ``starmap``).
PREDICTION_MODE = "classify"
STARMAP_MODE = "starmap"


@dataclass
class BaselineEvalSummary:
    """What one :func:`evaluate_baseline` call did."""

    solved: dict = field(default_factory=dict)  # "<category> <split>" -> images predicted now
    skipped: dict = field(default_factory=dict)  # "<category> <split>" -> images already done
    metrics_file: Path | None = None
    table_file: Path | None = None


def default_model_name(backbone: str, mode: str, refine: str = "none") -> str:
    """``Res50-Specific``, ``Res18-General``, ... (the backbone's label, :mod:`nemopose.backbones`;
    `` (soft)`` appended for soft decoding); ``StarMap`` for a StarMap network."""
    from ..backbones import backbone_label

    if mode == "starmap":
        return "StarMap"
    return f"{backbone_label(backbone)}-{mode.capitalize()}" + (" (soft)" if refine == "soft" else "")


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
    alignment: str | None = None,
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
        alignment: StarMap's viewpoint solver, ``'weighted'`` or ``'ransac'``, instead of
            the one its training config names (``BaselineConfig.alignment``).
    Raises:
        EvalError, CheckpointError, PreparedFormatError: the message names the file/field.
    """
    from ..engine.distributed import resolve_device
    from .binning import REFINE_MODES

    if refine not in REFINE_MODES:
        raise EvalError(f"refine must be one of {list(REFINE_MODES)}; got {refine!r}")
    if alignment not in (None, "weighted", "ransac"):
        raise EvalError(f"alignment must be 'weighted' or 'ransac'; got {alignment!r}")
    dev = resolve_device(device)
    owner = _runs_by_category(checkpoint, dev)
    if alignment is not None:
        for trained in {id(t): t for t in owner.values()}.values():
            if trained.mode == "starmap":
                trained.config = replace(trained.config, alignment=alignment)
    wanted = list(categories) if categories else sorted(owner)
    unknown = [c for c in wanted if c not in owner]
    if unknown:
        raise EvalError(f"no checkpoint under {checkpoint} knows category {unknown[0]!r} (known: {sorted(owner)})")
    loader = dict(batch_size=batch_size, num_workers=num_workers, pin_memory=dev.type == "cuda", progress=progress)

    with lock_out_dir(out_dir, "nemopose baseline evaluate"):  # one writer per folder, for the whole run
        return _evaluate_categories(owner, wanted, data_root, out_dir, splits, refine, model_name, dev, loader)


def _evaluate_categories(owner, wanted, data_root, out_dir, splits, refine, model_name, dev, loader):
    """:func:`evaluate_baseline` once the runs are loaded and the folder locked."""
    # every category's splits open (and their folders are checked) before any is evaluated
    plans = []
    for category in wanted:
        trained = owner[category]
        folder = PredictionFolder(out_dir, category)
        datasets = open_splits(data_root, category, splits, trained.layout.crop_sizes[category], f" of {category!r}")
        folder.check_settings(_settings(trained, refine, model_name, dev))
        folder.check_data(datasets)
        plans.append((folder, trained, datasets))

    summary = BaselineEvalSummary()
    for folder, trained, datasets in plans:
        loop = PredictionLoop(folder, **loader)
        for split, dataset in zip(splits, datasets):
            predict = partial(
                _predict_batch, trained=trained, category=folder.category, split=split, refine=refine, device=dev
            )
            mode = STARMAP_MODE if trained.mode == "starmap" else PREDICTION_MODE
            counts = loop.run(dataset, (mode,), predict)[mode]
            summary.solved[f"{folder.category} {split}"], summary.skipped[f"{folder.category} {split}"] = counts
    summary.metrics_file, summary.table_file = write_reports(out_dir)
    return summary


def _runs_by_category(checkpoint, device) -> dict:
    """``{category: TrainedBaseline}`` of the runs under ``checkpoint``; EvalError when two
    runs cover one category."""
    from .checkpoint import find_runs, load_baseline

    owner: dict[str, object] = {}
    for trained in [load_baseline(path, device) for path in find_runs(checkpoint)]:
        for cat in trained.categories:
            if cat in owner:
                raise EvalError(f"category {cat!r} is covered by two checkpoints: {owner[cat].path} and {trained.path}")
            owner[cat] = trained
    return owner


def _settings(trained, refine: str, model_name: str | None, device) -> dict:
    """What made a category's predictions (``settings.json``)."""
    from ..engine.checkpoint import weights_sha256

    cfg = trained.config
    if trained.mode == "starmap":
        return dict(
            model=model_name or default_model_name(cfg.backbone, trained.mode),
            method="starmap",
            mode=trained.mode,
            backbone=cfg.backbone,
            keypoint_scales=trained.keypoint_scales,
            peak_threshold=cfg.peak_threshold,
            **_starmap_solver_settings(trained),
            layout=trained.layout.to_json(),
            checkpoint=str(trained.path),
            checkpoint_step=trained.step,
            weights_sha256=weights_sha256(trained.model),
            device=device.type,
        )
    return dict(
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
        device=device.type,  # CPU and CUDA round differently: their predictions are not mixed
    )


def _starmap_solver_settings(trained) -> dict:
    """StarMap's alignment and canonical scales for ``settings.json``, only where they are
    not the first release's (weighted, isotropic): its prediction folders still resume."""
    out = {}
    if trained.config.alignment != "weighted":
        out["alignment"] = trained.config.alignment
    isotropic = {c: (float(v),) * 3 for c, v in trained.keypoint_scales.items()}
    if trained.canonical_scales != isotropic:
        out["canonical_scales"] = {c: list(v) for c, v in trained.canonical_scales.items()}
    return out


def _predict_batch(batch: dict, todo: dict, *, trained, category: str, split: str, refine: str, device):
    """:data:`~nemopose.eval.store.Predict` for a classifier or StarMap: one mode, so every
    image of the batch lacks it (``todo`` lists them all)."""
    if trained.mode == "starmap":
        yield STARMAP_MODE, _starmap_rows(batch, trained, category, split, device)
        return
    angles, bins, conf = _predict(trained, batch["image"], category, refine, device)
    yield PREDICTION_MODE, _rows(batch, angles, bins, conf, trained, category, split, refine)


@torch.no_grad()
def _starmap_rows(batch: dict, trained, category: str, split: str, device) -> list[dict]:
    """StarMap's prediction lines: the viewpoint of each image from its heatmap's peaks
    (:func:`~nemopose.baseline.starmap.starmap_rotation`); ``peaks``: how many were used."""
    from ..geometry import rotation_to_pose
    from .starmap import starmap_rotation

    output = trained.model(trained.layout.apply(batch["image"], category).to(device)).float().cpu()
    cfg, layout, scale = trained.config, trained.layout, trained.keypoint_scales[category]
    rotations, peaks = [], []
    for b in range(output.shape[0]):
        camera = {k: batch[k][b].tolist() for k in ("principal", "focal", "viewport", "distance")}
        R, n = starmap_rotation(
            output[b],
            camera,
            scale,
            cfg.peak_threshold,
            to_crop=lambda xy: layout.from_canvas(category, xy),
            alignment=cfg.alignment,
            canonical_scale=trained.canonical_scales[category],
        )
        rotations.append(R)
        peaks.append(n)
    angles = rotation_to_pose(torch.stack(rotations))
    gt = (batch["azimuth"].double(), batch["elevation"].double(), batch["theta"].double())
    errors = pose_errors(angles, gt)
    rows = []
    for b in range(len(batch["id"])):
        rows.append(
            {
                "id": batch["id"][b],
                "category": category,
                "split": split,
                "level": int(batch["level"][b]),
                "method": "starmap",
                "azimuth": float(angles[0][b]),
                "elevation": float(angles[1][b]),
                "theta": float(angles[2][b]),
                "peaks": peaks[b],
                "gt_azimuth": float(gt[0][b]),
                "gt_elevation": float(gt[1][b]),
                "gt_theta": float(gt[2][b]),
                "error": float(errors[b]),
                "error_deg": math.degrees(float(errors[b])),
            }
        )
    return rows
