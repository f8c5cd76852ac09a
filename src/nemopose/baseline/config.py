"""``BaselineConfig``: the settings of one classifier training run.

One run trains one network: a ``specific`` run one category, a ``general`` run all of
its categories. Saved as ``<run_dir>/config.json`` (atomically) at the start of every
run; :func:`load_baseline_config` reads it back, raising
:class:`~nemopose.engine.config.ConfigError` (a ValueError) naming the file and key for
unknown keys, wrong types and out-of-range values. The learning-rate fields have the
names and meaning of :class:`~nemopose.engine.config.TrainConfig`'s, so the schedule is
:func:`nemopose.engine.schedule.learning_rate`.
"""

from __future__ import annotations

import typing
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Literal

from ..backbones import BACKBONE_NAMES
from ..engine.config import (
    CONFIG_FILE,
    ConfigError,
    absolute_paths,
    check_field_type,
    check_ranges,
    field_label,
    read_config_file,
    save_config,
)

__all__ = ["BaselineConfig", "RESUMABLE_FIELDS", "CONFIG_FILE", "load_baseline_config", "save_baseline_config", "config_from_json"]


@dataclass(frozen=True)
class BaselineConfig:
    """Settings of one baseline run (defaults: the paper-scale ResNet50 setup).

    Attributes:
        data: prepared dataset folder.
        mode: ``specific`` (one category per network) or ``general`` (one for all).
        categories: the network's categories (exactly one for ``specific``).
        split: training split.
        backbone, pretrained: ``resnet50`` / ``resnet18``; ``imagenet`` / ``none``.
        azimuth_bins, elevation_bins, theta_bins: classes per angle
            (:meth:`PoseBins.default`; 24 / 12 / 24 = 15 degrees).
        input_scale: resize factor of every crop (:class:`InputLayout`).
        epochs, max_steps, batch_size: length of the run and images per optimiser step
            (over all processes); ``max_steps`` 0 means no limit besides ``epochs``.
        lr, weight_decay, lr_schedule, lr_milestones, lr_gamma, lr_min: Adam and the
            schedule (as in :class:`~nemopose.engine.config.TrainConfig`).
        augment: ``none`` or ``photometric`` (colour jitter, blur, noise; no geometric
            change, so the pose labels stay valid).
        occluder_patches: chance per training image of occlusion augmentation (patches
            of another training image over the object, as for NeMo; the labels stay).
        amp: bfloat16 autocast on CUDA (ignored on CPU).
        seed, device, num_workers: data order / initialisation seed, ``auto|cpu|cuda``,
            DataLoader workers.
        deterministic: deterministic CUDA kernels (as in
            :class:`~nemopose.engine.config.TrainConfig`).
        checkpoint_every, checkpoint_epochs, keep_checkpoints, log_every, progress: as
            in :class:`~nemopose.engine.config.TrainConfig`.
    """

    data: str = ""
    mode: Literal["specific", "general"] = "specific"
    categories: tuple[str, ...] = field(default=(), metadata={"flag": "category"})
    split: str = "train"
    backbone: Literal[BACKBONE_NAMES] = "resnet50"
    pretrained: Literal["imagenet", "none"] = "imagenet"
    azimuth_bins: int = 24
    elevation_bins: int = 12
    theta_bins: int = 24
    input_scale: float = 1.0
    epochs: int = 60
    max_steps: int = 0
    batch_size: int = 64
    lr: float = 1e-4
    weight_decay: float = 1e-4
    lr_schedule: Literal["constant", "step", "cosine"] = "step"
    lr_milestones: tuple[int, ...] = (40,)
    lr_gamma: float = 0.1
    lr_min: float = 0.0
    augment: Literal["none", "photometric"] = "none"
    occluder_patches: float = 0.0
    amp: bool = False
    seed: int = 0
    device: Literal["auto", "cpu", "cuda"] = "auto"
    deterministic: bool = False
    num_workers: int = 4
    checkpoint_every: int = 500
    checkpoint_epochs: int = 1
    keep_checkpoints: int = 2
    log_every: int = 10
    progress: bool = True

    def __post_init__(self):
        hints = typing.get_type_hints(BaselineConfig)
        for f in fields(self):
            check_field_type(hints[f.name], getattr(self, f.name), field_label("BaselineConfig", f))
            if hints[f.name] is float:  # JSON and Python may give ints for float fields
                object.__setattr__(self, f.name, float(getattr(self, f.name)))
        absolute_paths(self, ("data",))
        at_least_1 = ("azimuth_bins", "elevation_bins", "theta_bins", "epochs", "batch_size", "keep_checkpoints", "log_every")
        at_least_0 = ("max_steps", "num_workers", "checkpoint_every", "checkpoint_epochs")
        check_ranges(
            self,
            {
                **{name: (getattr(self, name) >= 1, ">= 1") for name in at_least_1},
                **{name: (getattr(self, name) >= 0, ">= 0") for name in at_least_0},
                "input_scale": (self.input_scale > 0, "> 0"),
                "lr": (self.lr > 0, "> 0"),
                "weight_decay": (self.weight_decay >= 0, ">= 0"),
                "lr_gamma": (self.lr_gamma > 0, "> 0"),
                "lr_min": (0 <= self.lr_min <= self.lr, f"in [0, lr = {self.lr}]"),
                "occluder_patches": (0.0 <= self.occluder_patches <= 1.0, "in [0, 1]"),
                "lr_milestones": (
                    all(m >= 0 for m in self.lr_milestones) and list(self.lr_milestones) == sorted(self.lr_milestones),
                    "non-negative epochs in increasing order",
                ),
            },
        )
        if len(set(self.categories)) != len(self.categories):
            raise ConfigError(f"BaselineConfig.categories has duplicates: {list(self.categories)}")
        if self.mode == "specific" and len(self.categories) > 1:
            raise ConfigError(f"a specific run trains one category; got {list(self.categories)} (use mode general, or one run per category)")

    def check_ready(self) -> None:
        """Raise :class:`ConfigError` unless ``data`` and ``categories`` are set."""
        if not self.data:
            raise ConfigError("BaselineConfig.data is not set (pass --data)")
        if not self.categories:
            raise ConfigError("BaselineConfig.categories is empty (pass --category)")

    def bins(self):
        """The :class:`~nemopose.baseline.binning.PoseBins` of this run."""
        from .binning import PoseBins

        return PoseBins.default(self.azimuth_bins, self.elevation_bins, self.theta_bins)

    def to_json(self) -> dict:
        out = asdict(self)
        out["categories"] = list(self.categories)
        out["lr_milestones"] = list(self.lr_milestones)
        return out

    def changed_fields(self, other: "BaselineConfig") -> list[str]:
        return [f.name for f in fields(self) if getattr(self, f.name) != getattr(other, f.name)]


#: Fields that may change when a run is resumed (they do not change what a step computes).
RESUMABLE_FIELDS = frozenset(
    {"data", "epochs", "max_steps", "device", "deterministic", "num_workers", "checkpoint_every", "checkpoint_epochs", "keep_checkpoints", "log_every", "progress"}
)


def config_from_json(obj, path="<config>") -> BaselineConfig:
    """A :class:`BaselineConfig` from decoded JSON (missing keys take their defaults)."""
    if not isinstance(obj, dict):
        raise ConfigError(f"{path}: expected a JSON object of baseline settings; got {type(obj).__name__}")
    known = {f.name for f in fields(BaselineConfig)}
    unknown = sorted(set(obj) - known)
    if unknown:
        raise ConfigError(f"{path}: unknown key '{unknown[0]}' (known keys: {', '.join(sorted(known))})")
    values = {k: (tuple(v) if k in ("categories", "lr_milestones") and isinstance(v, list) else v) for k, v in obj.items()}
    try:
        return BaselineConfig(**values)
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None


def save_baseline_config(config: BaselineConfig, run_dir) -> Path:
    """Write ``<run_dir>/config.json`` atomically; returns its path."""
    return save_config(config, run_dir)


def load_baseline_config(path) -> BaselineConfig:
    """Read a saved config (a ``config.json`` file or a run folder holding one)."""
    obj, path = read_config_file(path)
    return config_from_json(obj, path)
