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

from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Literal

from ..backbones import TRUNK_NAMES
from ..engine.config import CONFIG_FILE, read_config_file, save_config
from ..settings import (
    DEVICES,
    ConfigError,
    absolute_paths,
    bound_rules,
    check_names,
    check_ranges,
    check_types,
    given_options,
    setting,
)

__all__ = [
    "BaselineConfig",
    "RESUMABLE_FIELDS",
    "CONFIG_FILE",
    "load_baseline_config",
    "save_baseline_config",
    "config_from_json",
    "click_options",
    "cli_overrides",
]

#: The fields ``nemopose baseline train`` takes as its own options (``train_baselines``'
#: arguments: the data, the mode, which runs); every other field is an override.
COMMAND_FIELDS = ("data", "mode", "categories")


@dataclass(frozen=True)
class BaselineConfig:
    """Settings of one baseline run (defaults: the paper-scale ResNet50 setup).

    Each field is declared once, with its help and bounds (:func:`nemopose.settings.setting`):
    ``nemopose baseline train`` makes its options from them
    (:func:`nemopose.settings.click_options`; ``data``, ``mode`` and ``categories`` are
    that command's own options), and :meth:`__post_init__` checks them. ``mode`` is
    ``specific`` (one category per network: ``categories`` holds one), ``general`` (one
    network for all of ``categories``) or ``starmap`` (one StarMap network for all of
    ``categories``, :mod:`nemopose.baseline.starmap`; the bins are then unused and the
    ``heatmap_sigma`` .. ``head_channels`` fields are its own). The augmentation changes no
    geometry, so the pose labels stay valid. The bins are :meth:`PoseBins.default`'s
    (24 / 12 / 24 = 15 degrees).
    """

    data: str = setting("", "Prepared dataset folder (holding manifest.json).")
    mode: Literal["specific", "general", "starmap"] = setting(
        "specific",
        "specific: one classifier per category; general: one classifier for all categories; starmap: the StarMap "
        "keypoint network (one for all categories, trained on the keypoint annotations).",
    )
    categories: tuple[str, ...] = setting((), "The network's categories (one for a specific run).", flag="category")
    split: str = setting("train", "Training split (e.g. train, train_seen).")
    backbone: Literal[TRUNK_NAMES] = setting("resnet50", "ResNet trunk (resnet18 for CPU runs).")
    pretrained: Literal["imagenet", "none"] = setting(
        "imagenet", "Trunk initialisation: torchvision ImageNet weights or random."
    )
    azimuth_bins: int = setting(24, "Azimuth classes over 360 degrees (bin 0 centred on 0).", at_least=1)
    elevation_bins: int = setting(12, "Elevation classes over [-90, 90] degrees.", at_least=1)
    theta_bins: int = setting(24, "In-plane rotation classes over 360 degrees (bin 0 centred on 0).", at_least=1)
    input_scale: float = setting(
        1.0,
        "Resize every crop by this factor (general mode letterboxes all crops into the largest crop size first).",
        above=0,
    )
    epochs: int = setting(60, "Epochs (passes over the training split).", at_least=1)
    max_steps: int = setting(
        0,
        "Stop after this many optimiser steps per network (0: no limit); the schedule still spans --epochs.",
        at_least=0,
    )
    batch_size: int = setting(64, "Images per optimiser step (over all processes).", at_least=1)
    lr: float = setting(1e-4, "Adam learning rate before the schedule.", above=0)
    weight_decay: float = setting(1e-4, "Adam weight decay.", at_least=0)
    lr_schedule: Literal["constant", "step", "cosine"] = setting(
        "step", "constant; step = lr * gamma^(milestones passed); cosine = lr to --lr-min over --epochs."
    )
    lr_milestones: tuple[int, ...] = setting((40,), "Epochs of the step schedule (comma-separated).")
    lr_gamma: float = setting(0.1, "Factor of the step schedule at each milestone.", above=0)
    lr_min: float = setting(0.0, "Learning rate the cosine schedule ends at (at most --lr).", at_least=0)
    augment: Literal["none", "photometric"] = setting("none", "Colour jitter, blur and noise (labels stay valid).")
    occluder_patches: float = setting(
        0.0,
        "Chance per training image of patches of another training image pasted over the object (occlusion "
        "augmentation, as for NeMo; the labels stay).",
        at_least=0,
        at_most=1,
    )
    heatmap_sigma: float = setting(1.0, "StarMap: sd of the heatmap's Gaussians, in output cells (stride 4).", above=0)
    feature_weight: float = setting(
        1.0, "StarMap: weight of the canonical-coordinate and depth loss against the heatmap loss.", at_least=0
    )
    feature_radius: float = setting(
        1.5, "StarMap: the canonical and depth targets cover the cells within this many cells of a keypoint.", above=0
    )
    flip: bool = setting(
        False,
        "StarMap: mirror half of the training images left-right, the canonical x negated (for left-right symmetric "
        "categories, as PASCAL3D+'s and the benchmark's are).",
    )
    peak_threshold: float = setting(
        0.1,
        "StarMap: heatmap value a peak must exceed to be used for the viewpoint (at least 3 peaks are used).",
        at_least=0,
    )
    canonical_scale: Literal["isotropic", "per_axis"] = setting(
        "isotropic",
        "StarMap: canonical coordinates divided by the category's keypoint scale on every axis, or by each axis's "
        "own extent (so that the narrow lateral axis spans as much as the long one).",
    )
    alignment: Literal["weighted", "ransac"] = setting(
        "weighted",
        "StarMap: the viewpoint from the peaks by the paper's weighted alignment of all of them, or by RANSAC over "
        "triples of them (robust to peaks with wrong canonical coordinates).",
    )
    head_channels: tuple[int, ...] = setting(
        (256, 128, 64), "StarMap: widths of the three upsampling stages (strides 16, 8, 4; comma-separated)."
    )
    amp: bool = setting(False, "bfloat16 autocast on CUDA (ignored on CPU).")
    seed: int = setting(0, "Seed of the initialisation, data order and augmentation.")
    device: Literal[DEVICES] = setting("auto", "auto: CUDA when available.")
    deterministic: bool = setting(
        False,
        "Deterministic CUDA kernels (warn-only; cuDNN not benchmarked): a CUDA run repeats its numbers, more slowly.",
    )
    num_workers: int = setting(4, "DataLoader worker processes (0: main process).", at_least=0)
    checkpoint_every: int = setting(500, "Checkpoint every this many steps (0: never by count).", at_least=0)
    checkpoint_epochs: int = setting(1, "Also checkpoint every this many epochs (0: never by epoch).", at_least=0)
    keep_checkpoints: int = setting(2, "Newest checkpoints kept per run.", at_least=1)
    log_every: int = setting(10, "A metrics.jsonl line every this many steps.", at_least=1)
    progress: bool = setting(True, "Show a progress bar.")

    def __post_init__(self):
        check_types(self)  # ints given for float fields become floats
        absolute_paths(self, ("data",))
        check_names(self, ("categories", "split"))
        check_ranges(
            self,
            {
                **bound_rules(self),  # the bounds declared with the fields
                "lr_min": (0 <= self.lr_min <= self.lr, f"in [0, lr = {self.lr}]"),
                "lr_milestones": (
                    all(m >= 0 for m in self.lr_milestones) and list(self.lr_milestones) == sorted(self.lr_milestones),
                    "non-negative epochs in increasing order",
                ),
                "head_channels": (
                    len(self.head_channels) == 3 and all(c >= 1 for c in self.head_channels),
                    "three positive widths",
                ),
            },
        )
        if len(set(self.categories)) != len(self.categories):
            raise ConfigError(f"BaselineConfig.categories has duplicates: {list(self.categories)}")
        if self.mode == "specific" and len(self.categories) > 1:
            raise ConfigError(
                f"a specific run trains one category; got {list(self.categories)} (use mode general, or one run per "
                "category)"
            )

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
        out["head_channels"] = list(self.head_channels)
        return out

    def changed_fields(self, other: "BaselineConfig") -> list[str]:
        return [f.name for f in fields(self) if getattr(self, f.name) != getattr(other, f.name)]


#: Fields that may change when a run is resumed (they do not change what a step computes).
RESUMABLE_FIELDS = frozenset(
    {
        "data", "epochs", "max_steps", "device", "deterministic", "num_workers", "checkpoint_every",
        "checkpoint_epochs", "keep_checkpoints", "log_every", "progress",
    }
)  # fmt: skip


def config_from_json(obj, path="<config>") -> BaselineConfig:
    """A :class:`BaselineConfig` from decoded JSON (missing keys take their defaults)."""
    if not isinstance(obj, dict):
        raise ConfigError(f"{path}: expected a JSON object of baseline settings; got {type(obj).__name__}")
    known = {f.name for f in fields(BaselineConfig)}
    unknown = sorted(set(obj) - known)
    if unknown:
        raise ConfigError(f"{path}: unknown key '{unknown[0]}' (known keys: {', '.join(sorted(known))})")
    lists = ("categories", "lr_milestones", "head_channels")
    values = {k: (tuple(v) if k in lists and isinstance(v, list) else v) for k, v in obj.items()}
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


def click_options(func):
    """Decorate ``nemopose baseline train`` with one option per :class:`BaselineConfig`
    field but :data:`COMMAND_FIELDS` (:func:`nemopose.settings.click_options`): the
    field's help with its default, choices, click ranges from its bounds."""
    from ..settings import click_options as generate

    return generate(BaselineConfig, BaselineConfig(), skip=COMMAND_FIELDS)(func)


def cli_overrides(options: dict) -> dict:
    """The :class:`BaselineConfig` fields given on the command line (non-None values)."""
    return given_options(BaselineConfig, options)
