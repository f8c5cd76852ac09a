"""nemopose.engine: training loop, config, checkpoints, distributed helpers, logging.

    TrainConfig, PRESETS       typed settings with CLI help (``config``; no torch import)
    train, Trainer             the training loop (``trainer``)
    load_for_inference         a checkpoint -> TrainedNeMo (extractor, banks, meshes, ...)
    distributed                all rank logic (torchrun / DDP / gathers / sync BN)

Only ``config`` is imported eagerly, so ``nemopose --help`` does not import torch; the
other names load on first access.
"""

from .config import PRESETS, ConfigError, TrainConfig, load_config, save_config

__all__ = [
    "TrainConfig",
    "PRESETS",
    "ConfigError",
    "load_config",
    "save_config",
    "train",
    "Trainer",
    "TrainResult",
    "NonFiniteLossError",
    "TrainedNeMo",
    "CheckpointError",
    "load_for_inference",
    "latest_checkpoint",
    "save_checkpoint",
    "load_checkpoint",
    "learning_rate",
]

_LAZY = {
    "train": "trainer",
    "Trainer": "trainer",
    "TrainResult": "trainer",
    "NonFiniteLossError": "trainer",
    "TrainedNeMo": "checkpoint",
    "CheckpointError": "checkpoint",
    "load_for_inference": "checkpoint",
    "latest_checkpoint": "checkpoint",
    "save_checkpoint": "checkpoint",
    "load_checkpoint": "checkpoint",
    "learning_rate": "schedule",
}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        module = importlib.import_module(f".{_LAZY[name]}", __name__)
        return getattr(module, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))  # the lazy names too, for help() and tab completion
