"""``nemopose evaluate``: NeMo's poses for the test splits of a prepared dataset, and the tables.

The output folder is a prediction store (:mod:`nemopose.eval.store`: its layout, the
resume and the sharding), with the reports of :mod:`nemopose.eval.reports`; several
categories may share one, each category's checkpoint evaluated by its own call. Per
split and mode: ``<out>/predictions/<category>/<split>.<mode>.jsonl``.

``mode`` is ``given`` (the ground-truth subtype, the paper's setting) or ``all``
("w/o subtype": every subtype's mesh, the lowest loss wins); they are reported as two
models, ``<name>`` and ``<name> w/o subtype``.

Under ``torchrun`` image ``i`` of a split goes to rank ``i % world_size``; rank 0 checks
the folder, merges the shards once all ranks are done, then writes the metrics and tables
from every prediction file in ``<out>``.

A prediction line holds the predicted pose, the ground truth and the rotation error::

    {"id", "category", "split", "level", "mode", "azimuth", "elevation", "theta",
     "distance", "principal", "subtype", "loss", "init_loss", "init_index", "subtype_loss",
     "occluded_fraction", "gt_azimuth", "gt_elevation", "gt_theta", "gt_distance",
     "gt_subtype", "error", "error_deg"}

(angles in radians, ``subtype`` 0-based; ``error`` is the geodesic rotation error;
every field: ``docs/outputs.md``). A line of an occluded image (one with an occluder mask
and an object mask) also holds the occluder localisation counts of
:func:`~nemopose.eval.occluders.occluder_counts` (``occluder_pred_px``, ``occluder_true_px``,
``occluder_hit_px``, ``occluder_gt_clutter_px``), which the reports pool.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Sequence

import torch

from .metrics import pose_errors
from .nemo import build_solver, gt_subtype, load_model, pose_settings_json
from .occluders import occluder_counts
from .reports import write_reports
from .store import EvalError, PredictionFolder, PredictionLoop, Shard, lock_out_dir, open_splits

__all__ = ["EvalSummary", "SUBTYPE_MODES", "evaluate", "default_model_name"]

#: ``--subtype`` choices -> the prediction modes they run.
SUBTYPE_MODES = {"given": ("given",), "all": ("all",), "both": ("given", "all")}
_MODEL_NAMES = {"multi_cuboid": "NeMo-MultiCuboid", "single_cuboid": "NeMo-SingleCuboid", "cad": "NeMo"}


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


def default_model_name(mesh_type: str, objective: str = "contrastive") -> str:
    """The tables' name of a NeMo model: by its mesh type (``NeMo-MultiCuboid``), with
    " w/o contrastive" for a run of ``objective="accumulate"`` (the paper's ablation)."""
    name = _MODEL_NAMES.get(mesh_type, f"NeMo-{mesh_type}")
    return f"{name} w/o contrastive" if objective == "accumulate" else name


def evaluate(
    checkpoint,
    data_root,
    out_dir,
    *,
    splits: Sequence[str] = ("test", "test_L1", "test_L2", "test_L3"),
    pose_config=None,
    subtype: str = "given",
    batch_size: int = 32,
    num_workers: int = 2,
    device: str = "auto",
    model_name: str | None = None,
    rank: int | None = None,
    world_size: int | None = None,
    progress: bool = True,
    trust_extractor: bool | str = False,
) -> EvalSummary:
    """Evaluate a trained model on splits of a prepared dataset (see the module doc).

    Args:
        checkpoint: a checkpoint file, a training run directory (its latest checkpoint), or
            an already loaded :class:`~nemopose.engine.checkpoint.TrainedNeMo` (on ``device``).
        data_root: the prepared dataset (holding ``manifest.json``).
        out_dir: where predictions, metrics and tables go (created when missing).
        splits: splits of the model's category to evaluate.
        pose_config: :class:`~nemopose.pose.PoseConfig` (default: the published settings;
            its ``clutter_centers``: the clutter vectors, 1 for the normalised mean of the
            clutter bank).
        subtype: "given", "all" (w/o subtype) or "both".
        batch_size: images per feature-extraction and solver batch.
        device: "auto", "cpu" or "cuda".
        rank, world_size: this process's shard; None: from torchrun's environment (one
            process when unset). With explicit values no process group is used, and the
            merge and reports happen only when ``world_size`` is 1 (call
            :func:`~nemopose.eval.store.merge_shards` / :func:`~nemopose.eval.reports.write_reports`
            yourself otherwise).
        trust_extractor: load a checkpoint of a feature extractor of your own (True, or
            its ``'package.module:function'``; :func:`~nemopose.engine.checkpoint.load_for_inference`).
    """
    from ..engine.distributed import shutdown_distributed
    from ..pose import PoseConfig

    if subtype not in SUBTYPE_MODES:
        raise EvalError(f"subtype must be one of {sorted(SUBTYPE_MODES)}; got {subtype!r}")
    pose_config = pose_config or PoseConfig()
    ctx, shard, dev = _shard_of_this_process(rank, world_size, device)
    lock = None
    try:
        trained, solver, datasets = shard.on_every_rank(
            _load, checkpoint, data_root, splits, pose_config, dev, trust_extractor
        )
        folder = PredictionFolder(out_dir, trained.category)
        # one writer per folder for the whole run (rank 0 holds it for a torchrun group);
        # the processes of a manual split share it
        lock = shard.check(lock_out_dir, out_dir, "nemopose evaluate", shard.manual)
        # Manual shards start on their own: one that has not appended yet must not let
        # another with a typo in its settings take the folder over, so for them the
        # settings on file always hold.
        in_use = True if shard.manual else None
        shard.check(_check_folder, folder, _settings(trained, solver, model_name), datasets, in_use)
        loop = PredictionLoop(folder, shard, batch_size, num_workers, pin_memory=dev.type == "cuda", progress=progress)
        summary = EvalSummary(category=trained.category, rank=shard.rank)
        for split, dataset in zip(splits, datasets):
            predict = partial(_solve_batch, trained=trained, solver=solver, device=dev, dataset=dataset)
            for mode, counts in loop.run(dataset, SUBTYPE_MODES[subtype], predict).items():
                summary.solved[f"{split}.{mode}"], summary.skipped[f"{split}.{mode}"] = counts
        if not shard.manual:  # manual shards are merged and reported by the caller
            reports = shard.on_rank0(write_reports, out_dir)
            if shard.rank == 0:
                summary.metrics_file, summary.table_file = reports
        if shard.group:
            _sum_over_ranks(summary, dev)
        return summary
    finally:
        if lock is not None:
            lock.release()
        if ctx is not None:
            shutdown_distributed(ctx)


def _shard_of_this_process(rank, world_size, device: str):
    """``(ctx, shard, device)``: torchrun's process group (``ctx``, None for manual shards)
    and this process's :class:`Shard` and device."""
    from ..engine.distributed import init_distributed, resolve_device

    if rank is None or world_size is None:
        ctx = init_distributed(device)
        return ctx, Shard(ctx.rank, ctx.world_size, group=ctx.world_size > 1), ctx.device
    # manual shards on one machine: one GPU each, round robin
    return None, Shard(rank, world_size), resolve_device(device, rank)


def _load(checkpoint, data_root, splits, pose_config, device, trust_extractor):
    """The model, its solver and every split's dataset (all opened before any is solved)."""
    trained = load_model(checkpoint, device, trust_extractor)[0]
    solver = build_solver(trained, pose_config, device)
    return trained, solver, open_splits(data_root, trained.category, splits, trained.crop_size)


def _settings(trained, solver, model_name: str | None) -> dict:
    """What made a folder's predictions (``settings.json``): the model and the solver settings."""
    from ..engine.checkpoint import weights_sha256

    return dict(
        model=model_name or default_model_name(trained.mesh_type, getattr(trained.config, "objective", "contrastive")),
        mesh_type=trained.mesh_type,
        pose=pose_settings_json(solver),
        clutter_centers=solver.config.clutter_centers,
        checkpoint=str(trained.path),
        checkpoint_step=trained.step,
        # a retrained run at the same step differs
        weights_sha256=weights_sha256(trained.extractor, trained.mesh_model),
    )


def _check_folder(folder: PredictionFolder, settings: dict, datasets: Sequence, in_use: bool | None) -> None:
    folder.check_settings(settings, in_use=in_use)
    folder.check_data(datasets, in_use=in_use)


def _solve_batch(batch: dict, todo: dict[str, list[int]], *, trained, solver, device, dataset):
    """:data:`~nemopose.eval.store.Predict` for NeMo: the batch's features once, then per
    mode the poses of the images ``todo[mode]`` (``given``: with the ground-truth
    subtype's mesh; ``all``: every mesh tried), as rows."""
    with torch.no_grad():
        features = trained.extractor(batch["image"].to(device, non_blocking=True))
    gt_sub = gt_subtype(batch["cad_index"], trained.mesh_type, len(trained.meshes), str(dataset.records_file))
    occluded, wins_at_truth = _truth_clutter_wins(batch, features, solver, gt_sub)
    stride = batch["image"].shape[-2] // features.shape[-2]
    for mode, keep in todo.items():
        sel = torch.tensor(keep)
        result = solver.solve(
            features[sel.to(features.device)],
            batch["principal"][sel],
            batch["focal"][sel],
            batch["viewport"][sel],
            subtype=gt_sub[sel] if mode == "given" else None,
        )
        part = {k: (v[sel] if isinstance(v, torch.Tensor) else [v[b] for b in keep]) for k, v in batch.items()}
        rows = _rows(part, result, dataset.split, mode, trained.category, gt_sub[sel])
        if wins_at_truth is not None:  # occluder localisation against the true masks (eval/occluders.py)
            counts = occluder_counts(
                result.occluder, part["object_mask"], part["occluder_mask"], wins_at_truth[sel], stride
            )
            for row, count, has in zip(rows, counts, occluded[sel].tolist()):
                if has:
                    row.update(count)
        yield mode, rows


def _truth_clutter_wins(batch: dict, features, solver, gt_sub):
    """``(occluded, wins)``: (B,) bool, the images with an object mask and a true occluder,
    and (B, h, w) where the clutter model wins at each image's true pose and subtype (None
    when no image of the batch is occluded: nothing to measure)."""
    from ..geometry import PascalCamera

    has_mask = torch.as_tensor(batch["has_object_mask"], dtype=torch.bool).reshape(-1)
    occluded = batch["occluder_mask"].flatten(1).any(1) & has_mask
    if not bool(occluded.any()):
        return occluded, None
    f64 = lambda name: batch[name].to(torch.float64)  # noqa: E731
    truth = PascalCamera(f64("azimuth"), f64("elevation"), f64("theta"), f64("distance"), f64("principal"),
                         f64("focal"), f64("viewport"))  # fmt: skip
    stride = batch["image"].shape[-2] / features.shape[-2]
    return occluded, solver.clutter_wins_at(features, truth, gt_sub, stride=stride)


def _rows(batch: dict, result, split: str, mode: str, category: str, gt_sub: torch.Tensor) -> list[dict]:
    """One prediction line per image of ``batch`` (the module doc)."""
    pred = (result.azimuth, result.elevation, result.theta)
    gt = (batch["azimuth"].double(), batch["elevation"].double(), batch["theta"].double())
    errors = pose_errors(pred, gt)
    rows = []
    for b, rec in enumerate(result.records()):
        error = float(errors[b])
        row = dict(id=batch["id"][b], category=category, split=split, level=int(batch["level"][b]), mode=mode, **rec)
        row.update(
            gt_azimuth=float(gt[0][b]),
            gt_elevation=float(gt[1][b]),
            gt_theta=float(gt[2][b]),
            gt_distance=float(batch["distance"][b]),
            gt_subtype=int(gt_sub[b]),
            error=error,
            error_deg=math.degrees(error),
        )
        rows.append(row)
    return rows


def _sum_over_ranks(summary: EvalSummary, device) -> None:
    """Make ``summary``'s counts the group's: summed over every rank."""
    from ..engine.distributed import all_reduce_sum

    keys = sorted(summary.solved)
    mine = torch.tensor([[summary.solved[k], summary.skipped[k]] for k in keys], dtype=torch.int64, device=device)
    counts = all_reduce_sum(mine)  # on the group's device: NCCL reduces CUDA tensors only
    for key, (solved, skipped) in zip(keys, counts.tolist()):
        summary.solved[key], summary.skipped[key] = solved, skipped
