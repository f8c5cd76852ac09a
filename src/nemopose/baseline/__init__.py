"""Pose-as-classification baselines (the paper's Res50-Specific / Res50-General).

A ResNet (``resnet50``, or ``resnet18`` for CPU runs) with global average pooling and
three linear heads classifies azimuth, elevation and theta into bins, trained with one
cross-entropy per angle on the same prepared crops as NeMo and evaluated by the same
metric code. ``specific``: one network per category; ``general``: one network for all
categories (crops letterboxed into one input size).

    PoseBins, AngleBins          the bins, angle -> bin, bin -> angle (``binning``)
    PoseClassifier, InputLayout  the network and its input placement (``model``)
    BaselineConfig               the settings of a run (``config``)
    train_baseline(s)            training (``train``)
    load_baseline                a checkpoint -> TrainedBaseline (``checkpoint``)
    evaluate_baseline            predictions, metrics.json, table.md (``evaluate``)

Binning (defaults, see :mod:`nemopose.baseline.binning` and ``docs/baselines.md``):
15-degree bins; 24 azimuth bins centred on multiples of 15 degrees over ``[0, 2 pi)``,
12 elevation bins over ``[-90, 90]`` degrees, 24 theta bins centred on multiples of 15
degrees over ``(-pi, pi]``. A prediction is the centre of the arg-max bin, or with
``refine='soft'`` the soft-argmax over that bin and its two neighbours (stays inside the
bin).

Only ``config`` is imported eagerly (no torch import); the rest load on first access.
"""

from .config import BaselineConfig, load_baseline_config

__all__ = [
    "AngleBins",
    "PoseBins",
    "REFINE_MODES",
    "wrap_angle",
    "BaselineConfig",
    "load_baseline_config",
    "PoseClassifier",
    "InputLayout",
    "BaselineInputError",
    "BaselineSamples",
    "BaselineTrainer",
    "train_baseline",
    "train_baselines",
    "TrainedBaseline",
    "load_baseline",
    "load_baseline_checkpoint",
    "find_runs",
    "evaluate_baseline",
    "BaselineEvalSummary",
]

_LAZY = {
    "AngleBins": "binning",
    "PoseBins": "binning",
    "REFINE_MODES": "binning",
    "wrap_angle": "binning",
    "PoseClassifier": "model",
    "InputLayout": "model",
    "BaselineInputError": "model",
    "BaselineSamples": "train",
    "BaselineTrainer": "train",
    "train_baseline": "train",
    "train_baselines": "train",
    "TrainedBaseline": "checkpoint",
    "load_baseline": "checkpoint",
    "load_baseline_checkpoint": "checkpoint",
    "find_runs": "checkpoint",
    "evaluate_baseline": "evaluate",
    "BaselineEvalSummary": "evaluate",
}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))  # the lazy names too, for help() and tab completion
