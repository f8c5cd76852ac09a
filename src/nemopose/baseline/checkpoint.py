"""Baseline checkpoints: what they hold, loading them, and finding the runs of a folder.

A checkpoint (``<run_dir>/checkpoints/step_00001234.pt``, written atomically by
:func:`nemopose.engine.checkpoint.save_checkpoint` with the sha256 of each tensor, read with
``weights_only=True`` and checked against them; non-finite weights are refused):

======================  ===========================================================
``format``, ``version`` ``'nemopose-baseline-checkpoint'``, 1
``config``              the run's :class:`BaselineConfig` as a JSON-like dict
``mode``                ``'specific'``, ``'general'`` or ``'starmap'``; ``categories``: list of str
``layout``              :class:`InputLayout` as JSON (crop sizes, scale, canvas)
``bins``                :class:`PoseBins` as JSON
``model``               :class:`PoseClassifier` (or, mode ``starmap``,
                        :class:`~nemopose.baseline.starmap.StarMapNet`) state dict
``keypoint_scales``     mode ``starmap`` only: category -> the scale of its canonical
                        coordinates and depths
``canonical_scales``    mode ``starmap``, optional: category -> [x, y, z] scales of the
                        canonical coordinates (absent: ``keypoint_scales`` on every axis)
``optimizer``           Adam state dict
``step``                optimiser steps done; ``epoch``: epoch of the next step;
                        ``steps_per_epoch``, ``num_samples``: the data order it assumes
``nemopose_version``    str
======================  ===========================================================

A ``nemopose baseline train --out DIR`` folder holds one run folder per network:
``DIR/<category>/`` for each specific network, ``DIR/general/`` for the general one
(:func:`find_runs`), and ``DIR/starmap/`` for a StarMap network.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from ..data.format import is_finite_number
from ..engine.checkpoint import CheckpointError, latest_checkpoint, read_run_checkpoint
from ..settings import name_problem

__all__ = [
    "BASELINE_CHECKPOINT_FORMAT",
    "BASELINE_CHECKPOINT_VERSION",
    "TrainedBaseline",
    "load_baseline_checkpoint",
    "load_baseline",
    "find_runs",
]

BASELINE_CHECKPOINT_FORMAT = "nemopose-baseline-checkpoint"
BASELINE_CHECKPOINT_VERSION = 1
_REQUIRED = ("config", "mode", "categories", "layout", "bins", "model", "step")


def find_runs(path) -> list[Path]:
    """The checkpoints a path stands for: a checkpoint file itself; the latest checkpoint
    of a run folder; or, for a ``baseline train --out`` folder, the latest checkpoint of
    each run folder inside it (sorted by name). Raises :class:`CheckpointError` when
    there is none."""
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise CheckpointError(f"{path}: no such checkpoint file or folder")
    latest = latest_checkpoint(path)
    if latest is not None:
        return [latest]
    found = [c for sub in sorted(p for p in path.iterdir() if p.is_dir()) if (c := latest_checkpoint(sub)) is not None]
    if not found:
        raise CheckpointError(f"{path}: no checkpoint (checkpoints/step_*.pt) in it or in its run folders")
    return found


def load_baseline_checkpoint(path_or_run_dir, map_location="cpu") -> dict:
    """Read and validate a baseline checkpoint (a file, or a run folder's latest); the
    dict gets ``'path'`` added. Errors name the file and the field."""
    return read_run_checkpoint(
        path_or_run_dir,
        fmt=BASELINE_CHECKPOINT_FORMAT,
        version=BASELINE_CHECKPOINT_VERSION,
        required=_REQUIRED,
        what="baseline checkpoint",
        hints={"nemopose-checkpoint": "it is a NeMo checkpoint, which nemopose evaluate, infer and visualize read"},
        map_location=map_location,
    )


@dataclass
class TrainedBaseline:
    """A trained classifier ready for prediction.

    Attributes:
        model: the :class:`~nemopose.baseline.model.PoseClassifier`, in eval mode.
        config: the run's :class:`~nemopose.baseline.config.BaselineConfig`.
        bins: its :class:`~nemopose.baseline.binning.PoseBins`.
        layout: its :class:`~nemopose.baseline.model.InputLayout`.
        mode: ``'specific'``, ``'general'`` or ``'starmap'``; ``categories``: the categories it knows.
        step: optimiser steps trained; ``path``: the checkpoint file.
        keypoint_scales: StarMap's category -> canonical-coordinate scale (None otherwise).
        canonical_scales: StarMap's category -> (x, y, z) scales of its canonical channels.
    """

    model: object
    config: object
    bins: object
    layout: object
    mode: str
    categories: list
    step: int = 0
    path: str = ""
    keypoint_scales: dict | None = None
    canonical_scales: dict | None = None


def load_baseline(path_or_run_dir, device="cpu") -> TrainedBaseline:
    """Load a baseline checkpoint for prediction; everything needed is inside it."""
    from .binning import PoseBins
    from .config import config_from_json
    from .model import InputLayout, PoseClassifier

    state = load_baseline_checkpoint(path_or_run_dir)
    path = state["path"]
    try:
        config = config_from_json(state["config"], f"{path} (field 'config')")
        bins = PoseBins.from_json(state["bins"], f"{path}, field bins")
        layout = InputLayout.from_json(state["layout"], f"{path}, field layout")
    except ValueError as err:
        raise CheckpointError(str(err)) from None
    names = state["categories"] if isinstance(state["categories"], (list, tuple)) else [state["categories"]]
    problem = next((name_problem(c) for c in names if name_problem(c)), None)
    if problem:  # folder names of every output (predictions/<category>)
        raise CheckpointError(f"{path}: field 'categories': {problem}")
    weights = state["model"] if isinstance(state["model"], dict) else {}
    for name, value in weights.items():  # a corrupt model is refused, never turned into predictions
        if isinstance(value, torch.Tensor) and value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise CheckpointError(f"{path}: tensor 'model.{name}' holds non-finite values (NaN, inf): a corrupt model")
    scales = axes = None
    if str(state["mode"]) == "starmap":
        from .starmap import StarMapNet

        scales = state.get("keypoint_scales")
        if not isinstance(scales, dict) or set(scales) != {str(c) for c in state["categories"]}:
            raise CheckpointError(f"{path}: field 'keypoint_scales' must give a scale for each of its categories")
        for name, value in scales.items():  # a corrupt scale would turn every pose into garbage
            if not is_finite_number(value) or value <= 0:
                raise CheckpointError(
                    f"{path}: field 'keypoint_scales.{name}' must be a positive number; got {value!r}"
                )
        axes = _canonical_scales(state, path, scales)
        model = StarMapNet(config.backbone, "none", config.head_channels, progress=False)
    else:
        model = PoseClassifier(config.backbone, "none", bins.counts, progress=False)
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as err:
        raise CheckpointError(f"{path}: weights do not fit the model of its config (field 'model'): {err}") from err
    return TrainedBaseline(
        model=model.to(device).eval(),
        config=config,
        bins=bins,
        layout=layout,
        mode=str(state["mode"]),
        categories=[str(c) for c in state["categories"]],
        step=int(state["step"]),
        path=path,
        keypoint_scales={str(c): float(v) for c, v in scales.items()} if scales is not None else None,
        canonical_scales=axes,
    )


def _canonical_scales(state: dict, path, scales: dict) -> dict:
    """The checkpoint's ``canonical_scales``, checked; a checkpoint from before them (none)
    used the keypoint scale on every axis."""
    axes = state.get("canonical_scales")
    if axes is None:
        return {str(c): (float(v),) * 3 for c, v in scales.items()}
    if not isinstance(axes, dict) or set(axes) != set(scales):
        raise CheckpointError(f"{path}: field 'canonical_scales' must give three scales for each of its categories")
    for name, value in axes.items():
        ok = isinstance(value, (list, tuple)) and len(value) == 3
        if not ok or not all(is_finite_number(v) and v > 0 for v in value):
            raise CheckpointError(
                f"{path}: field 'canonical_scales.{name}' must be three positive numbers; got {value!r}"
            )
    return {str(c): tuple(float(v) for v in value) for c, value in axes.items()}
