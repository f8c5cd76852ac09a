"""``TrainConfig``: every setting of a training run, typed, with help text, and presets.

The resolved config is written to ``<run_dir>/config.json`` at the start of every run and
read back with :func:`load_config` (unknown keys, wrong types and out-of-range values
raise :class:`ConfigError` naming the file and the key). Each field is declared once
with :func:`nemopose.settings.setting` (default and help); the ``nemopose train`` command
builds one option per field from it (:func:`click_options`), so the CLI and the config
cannot drift apart. Which settings a run starts from (a preset, a config file, or on
``--resume`` the run's own ``config.json``, then the flags) is :func:`resolve_config`.

Presets (:data:`PRESETS`):

* ``paper``: the published setup (ResNet50, ImageNet weights, Adam lr 1e-4,
  weight decay 1e-4, global batch 108, 800 epochs, constant learning rate);
* ``gpu-quick``: one GPU, a shorter run (batch 32, 100 epochs, bfloat16 autocast);
* ``cpu-quick``: a small CPU run (ResNet18 from scratch, batch 8, 2 epochs);
* ``no-contrastive``: the paper's ablation "NeMo w/o contrastive": ImageNet ResNet50
  features without trained layers after the trunk (``resnet50-upsample``), the banks only
  accumulated over one pass of the training images (``objective="accumulate"``).

This module is light (no torch import) so that ``nemopose --help`` stays fast.
"""

from __future__ import annotations

import json
import typing
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any, Literal

from ..backbones import BACKBONE_NAMES, backbone_spec
from ..settings import (  # noqa: F401 - absolute_paths, check_field_type, check_ranges, field_label: re-exported
    DEVICES,
    ConfigError,
    absolute_paths,
    check_field_type,
    check_names,
    check_ranges,
    check_types,
    field_label,
    field_types,
    given_options,
    setting,
)

__all__ = [
    "TrainConfig",
    "ConfigError",
    "PRESETS",
    "DEFAULT_PRESET",
    "RESUMABLE_FIELDS",
    "load_config",
    "save_config",
    "read_config_file",
    "config_from_json",
    "click_options",
    "cli_overrides",
    "apply_overrides",
    "resolve_config",
    "SettingsConflict",
    "CONFIG_FILE",
]

CONFIG_FILE = "config.json"


@dataclass(frozen=True)
class TrainConfig:
    """Settings of one NeMo training run (one category, one mesh type).

    ``batch_size`` is the *global* batch: the images of one optimiser step summed over
    all processes and all accumulation steps. Each step's batch is split into
    ``accumulation_steps`` consecutive chunks, and each chunk into ``world_size``
    consecutive per-process parts, so the result does not depend on how many processes
    share the work (see :mod:`nemopose.engine.trainer`).
    """

    # -- data
    data: str = setting("", "Prepared dataset folder (holding manifest.json).")
    category: str = setting("", "Category to train (one model per category).")
    mesh_type: Literal["multi_cuboid", "single_cuboid", "cad"] = setting(
        "multi_cuboid",
        "Mesh of the neural mesh model: one cuboid per subtype, one for all, or the CAD models.",
        flag="mesh",
    )
    split: str = setting("train", "Split of the prepared dataset to train on (e.g. train, train_seen).")
    # -- model
    objective: Literal["contrastive", "accumulate"] = setting(
        "contrastive",
        "What a run trains: contrastive = the backbone by NeMo's contrastive loss, the banks updated after each step; "
        "accumulate = nothing but the banks (the ablation 'w/o contrastive'): passes over the training images, each "
        "vertex row the normalised mean of its features over every image where it is visible, the clutter bank the "
        "background cells; no gradient, no optimiser step, the extractor in eval mode.",
    )
    backbone: Literal[BACKBONE_NAMES] = setting(
        "resnet50",
        "Feature backbone (resnet50 as in the paper; resnet18 for CPU work; resnet50-release: the published "
        "release's network, layer for layer, whose trained models `nemopose import release` reads; "
        "resnet50-upsample, resnet18-upsample: the trunk's layer2 and layer3 upsampled to stride 8, no layer after "
        "the trunk, feature_dim its channels: 1536, 384).",
    )
    pretrained: Literal["imagenet", "none"] = setting(
        "imagenet", "Backbone initialisation: torchvision ImageNet weights or random."
    )
    init_from: str = setting(
        "",
        "Start the backbone from a NeMo checkpoint (file or run folder) instead of --pretrained, e.g. another mesh "
        "type's run; the feature banks start afresh. Empty: no.",
    )
    extractor: str = setting(
        "",
        "A feature extractor of your own, as 'package.module:function': called as function(config, pretrained) "
        "(pretrained: 'imagenet' or 'none') it returns an nn.Module mapping (B, 3, H, W) RGB in [0, 1] to "
        "(B, feature_dim, H/8, W/8) unit features; it must be importable wherever the run is loaded "
        "(PYTHONPATH=. for a module in the working directory), and be named again (--extractor) to resume the run "
        "or load it, since its import runs its code. --backbone and --decoder-channels are then unused. "
        "Empty: the ResNet of --backbone with its decoder.",
    )
    feature_dim: int = setting(128, "Length of the unit feature vectors (128 in the paper).")
    decoder_channels: tuple[int, ...] = setting(
        (), "Widths of the two decoder stages (comma-separated; empty: the backbone's default, 512,256 for resnet50)."
    )
    batch_norm: Literal["sync", "local", "frozen"] = setting(
        "sync",
        "BatchNorm statistics: sync = over the whole (micro-)batch of all processes (equals a single-process run); "
        "local = per process; frozen = running statistics fixed (eval-mode BN), affine parameters trained.",
    )
    # -- feature banks
    num_clutter: int = setting(2560, "Rows of the clutter (background) feature bank (num_noise * max_group = 5 * 512).")
    bank_momentum: float = setting(
        0.9, "Momentum m of the vertex bank update theta <- normalize(m theta + (1 - m) mean f)."
    )
    vertex_mean: Literal["visible", "batch"] = setting(
        "visible", "Vertex bank update mean: over the images where the vertex is visible, or over the batch (release)."
    )
    # -- loss
    temperature: float = setting(0.07, "Softmax temperature T of the logits f . theta / T.")
    num_background: int = setting(5, "Background cells sampled per image (see background_cells).")
    background_cells: Literal["no_vertex", "no_visible_vertex"] = setting(
        "no_visible_vertex",
        "Cells the background cells are drawn from: no_vertex = cells without any projected vertex, visible or "
        "hidden (the release, and the paper presets); no_visible_vertex = cells without a visible vertex.",
    )
    remove_near_pix: float = setting(
        48.0, "Vertices closer than this many crop pixels (2D) are not negatives of each other."
    )
    clutter_weight: float = setting(0.005, "Weight of the clutter logits inside the softmax denominator.")
    clutter_reg_weight: float = setting(0.1, "Weight of mean(background feature . vertex bank) in the loss.")
    # -- optimisation
    epochs: int = setting(800, "Epochs to train (passes over the training split).")
    max_steps: int = setting(
        0, "Stop after this many optimiser steps in total (0: no limit); the schedule still spans --epochs."
    )
    batch_size: int = setting(108, "Global batch: images per optimiser step over all processes and accumulation steps.")
    accumulation_steps: int = setting(1, "Split each batch into this many chunks whose gradients are accumulated.")
    accumulate: Literal["mean", "sum"] = setting(
        "mean",
        "How the chunks' gradients add up: mean = the gradient of the whole batch's loss (each chunk weighted by its "
        "share of the batch's loss terms); sum = the sum of each chunk's own loss gradient (the release, whose "
        "optimiser stepped on the summed gradients of 10 batches).",
    )
    bank_update: Literal["step", "chunk"] = setting(
        "step",
        "When the feature banks are updated: step = once per optimiser step, from the whole batch; chunk = after "
        "each accumulation chunk, so the next chunk's loss sees the updated banks (the release: every batch).",
    )
    lr: float = setting(1e-4, "Adam learning rate (before the schedule).")
    weight_decay: float = setting(1e-4, "Adam weight decay (L2 added to the gradient, as torch.optim.Adam does).")
    lr_schedule: Literal["constant", "step", "cosine"] = setting(
        "constant",
        "Learning-rate schedule: constant; step = lr * gamma^(number of milestones <= epoch); "
        "cosine = from lr to --lr-min over all steps of --epochs.",
    )
    lr_milestones: tuple[int, ...] = setting(
        (), "Epochs at which the step schedule multiplies the lr by --lr-gamma (comma-separated)."
    )
    lr_gamma: float = setting(0.2, "Factor of the step schedule at each milestone (compounding).")
    lr_min: float = setting(0.0, "Final learning rate of the cosine schedule.")
    amp: bool = setting(False, "Mixed precision (torch.autocast) on CUDA; the loss stays float32. Ignored on CPU.")
    amp_dtype: Literal["bfloat16", "float16"] = setting("bfloat16", "Autocast dtype; float16 adds a gradient scaler.")
    augment: Literal["none", "photometric"] = setting(
        "none", "Training augmentation: photometric = colour jitter, blur and noise (annotations stay valid)."
    )
    occluder_patches: float = setting(
        0.0,
        "Chance per training image of occlusion augmentation: patches of another training image pasted over "
        "the object (CutMix-like); the vertices under them count as hidden.",
    )
    patch_background: Literal["anywhere", "under_patch"] = setting(
        "anywhere",
        "Where a patched image's background cells are drawn: anywhere = any free cell (a patch's cells are free); "
        "under_patch = first from the cells the occluder patches mostly cover, so that what an occluder looks like "
        "is trained as clutter (the rest anywhere free).",
    )
    # -- runtime
    seed: int = setting(0, "Seed of the model initialisation, the data order, background cells and augmentation.")
    device: Literal[DEVICES] = setting("auto", "Device: cuda when available (auto), or force cpu / cuda.")
    deterministic: bool = setting(
        False,
        "Deterministic CUDA kernels (torch.use_deterministic_algorithms, warn-only; cuDNN not benchmarked): "
        "a CUDA run repeats its numbers, more slowly. CPU training is deterministic anyway.",
    )
    num_workers: int = setting(4, "DataLoader worker processes per training process (0: load in the main process).")
    checkpoint_every: int = setting(500, "Write a checkpoint every this many steps (0: never by step count).")
    checkpoint_epochs: int = setting(
        1, "Also write one at the end of every this many epochs (0: never by epoch); always at the end."
    )
    keep_checkpoints: int = setting(2, "How many of the newest checkpoints to keep (older ones are deleted).")
    log_every: int = setting(10, "Append a line to metrics.jsonl every this many steps (and at the last step).")
    progress: bool = setting(True, "Show a progress bar (on the main process).")

    def __post_init__(self):
        check_types(self)  # ints given for float fields become floats
        absolute_paths(self, ("data", "init_from"))
        check_names(self, ("category", "split"))
        at_least_1 = (
            "feature_dim",
            "num_clutter",
            "epochs",
            "batch_size",
            "accumulation_steps",
            "keep_checkpoints",
            "log_every",
        )
        at_least_0 = ("max_steps", "num_background", "num_workers", "checkpoint_every", "checkpoint_epochs")
        check_ranges(
            self,
            {
                **{name: (getattr(self, name) >= 1, ">= 1") for name in at_least_1},
                **{name: (getattr(self, name) >= 0, ">= 0") for name in at_least_0},
                "lr": (self.lr > 0, "> 0"),
                "weight_decay": (self.weight_decay >= 0, ">= 0"),
                "lr_gamma": (self.lr_gamma > 0, "> 0"),
                "lr_min": (0 <= self.lr_min <= self.lr, f"in [0, lr = {self.lr}]"),
                "temperature": (self.temperature > 0, "> 0"),
                "clutter_weight": (self.clutter_weight > 0, "> 0"),
                "remove_near_pix": (self.remove_near_pix >= 0, ">= 0"),
                "bank_momentum": (0.0 <= self.bank_momentum <= 1.0, "in [0, 1]"),
                "occluder_patches": (0.0 <= self.occluder_patches <= 1.0, "in [0, 1]"),
                "lr_milestones": (
                    all(m >= 0 for m in self.lr_milestones) and list(self.lr_milestones) == sorted(self.lr_milestones),
                    "non-negative epochs in increasing order",
                ),
                "decoder_channels": (
                    not self.decoder_channels or (len(self.decoder_channels) == 2 and min(self.decoder_channels) >= 1),
                    "empty or two positive widths",
                ),
            },
        )
        self._check_upsample_width()
        if self.batch_size < self.accumulation_steps:
            raise ConfigError(
                f"TrainConfig.batch_size ({self.batch_size}) must be at least accumulation_steps "
                f"({self.accumulation_steps})"
            )

    def _check_upsample_width(self) -> None:
        """An ``upsample`` backbone has no head: ``feature_dim`` must be its stages' width
        and ``decoder_channels`` empty (ConfigError naming the field otherwise)."""
        width = backbone_spec(self.backbone).upsampled_dim
        if self.extractor or width is None:
            return
        if self.feature_dim != width:
            raise ConfigError(
                f"TrainConfig.feature_dim must be {width} with backbone {self.backbone} (the channels of its layer2 "
                f"and layer3, which it concatenates without a head); got {self.feature_dim}: pass --feature-dim "
                f"{width} (the no-contrastive preset does)"
            )
        if self.decoder_channels:
            raise ConfigError(
                f"TrainConfig.decoder_channels must be empty with backbone {self.backbone} (it has no decoder); "
                f"got {','.join(map(str, self.decoder_channels))}"
            )

    # -- derived settings ----------------------------------------------------------------
    def loss_config(self):
        """The :class:`nemopose.model.ContrastiveLossConfig` of this run (stride 8)."""
        from ..model import ContrastiveLossConfig

        return ContrastiveLossConfig(
            temperature=self.temperature,
            stride=8,
            num_background=self.num_background,
            background_cells=self.background_cells,
            remove_near_pix=self.remove_near_pix,
            clutter_weight=self.clutter_weight,
            clutter_reg_weight=self.clutter_reg_weight,
        )

    def build_extractor(self, pretrained: str | None = None, progress: bool = True):
        """The feature extractor of this config: :class:`nemopose.model.FeatureExtractor`,
        the release's network for a ``release`` backbone (:mod:`nemopose.model.release`),
        :class:`nemopose.model.UpsampledResNet` for an ``upsample`` one,
        or the ``extractor`` factory's module (``pretrained`` overrides the config's
        initialisation, e.g. ``'none'`` before loading weights)."""
        from ..model import FeatureExtractor

        if self.extractor:
            return _custom_extractor(self, pretrained or self.pretrained)
        network = backbone_spec(self.backbone).network
        if network == "release":
            from ..model.release import ReleaseFeatureExtractor

            return ReleaseFeatureExtractor(pretrained or self.pretrained, self.feature_dim, progress)
        if network == "upsample":
            from ..model import UpsampledResNet

            return UpsampledResNet(self.backbone, pretrained or self.pretrained, progress)
        return FeatureExtractor(
            backbone=self.backbone,
            pretrained=pretrained or self.pretrained,
            feature_dim=self.feature_dim,
            decoder_channels=self.decoder_channels or None,
            progress=progress,
        )

    def check_ready(self) -> None:
        """Raise :class:`ConfigError` unless the fields a run needs are set."""
        for name, flag in (("data", "--data"), ("category", "--category")):
            if not getattr(self, name):
                raise ConfigError(f"TrainConfig.{name} is not set (pass {flag})")

    def to_json(self) -> dict:
        out = asdict(self)
        out["lr_milestones"] = list(self.lr_milestones)
        out["decoder_channels"] = list(self.decoder_channels)
        return out

    def changed_fields(self, other: "TrainConfig") -> list[str]:
        """Names of the fields whose values differ between ``self`` and ``other``."""
        return [f.name for f in fields(self) if getattr(self, f.name) != getattr(other, f.name)]


# -- JSON ---------------------------------------------------------------------------------


def _custom_extractor(config: "TrainConfig", pretrained: str):
    """``config.extractor`` ('package.module:function') imported and called; ConfigError
    naming the field when it cannot be imported or does not return a module."""
    import importlib
    import inspect

    import torch.nn as nn

    where = f"extractor {config.extractor!r}"
    module_name, _, function_name = config.extractor.partition(":")
    if not module_name or not function_name:
        raise ConfigError(f"{where}: expected 'package.module:function'")
    try:
        factory = getattr(importlib.import_module(module_name), function_name)
    except ImportError as err:
        raise ConfigError(
            f"{where}: cannot import {module_name} ({err}); it must be importable (on PYTHONPATH, e.g. PYTHONPATH=. "
            f"for a "
            "module in the working directory)"
        ) from err
    except AttributeError:
        raise ConfigError(f"{where}: module {module_name} has no {function_name!r}") from None
    if not callable(factory):
        raise ConfigError(f"{where}: {function_name!r} is not a function")
    try:
        inspect.signature(factory).bind(config, pretrained)
    except TypeError as err:
        raise ConfigError(
            f"{where}: must take (config, pretrained); {function_name}{inspect.signature(factory)} does not ({err})"
        ) from None
    except ValueError:  # a builtin without a readable signature: let the call tell
        pass
    extractor = factory(config, pretrained)
    if not isinstance(extractor, nn.Module):
        raise ConfigError(f"{where}: returned {type(extractor).__name__}, not a torch.nn.Module")
    return extractor


def config_from_json(obj: Any, path="<config>") -> TrainConfig:
    """Build a :class:`TrainConfig` from decoded JSON; missing keys take their defaults.

    Raises:
        ConfigError: not an object, an unknown key, a wrong type or an out-of-range value;
            the message names ``path`` and the key.
    """
    if not isinstance(obj, dict):
        raise ConfigError(f"{path}: expected a JSON object of training settings; got {type(obj).__name__}")
    known = {f.name: f for f in fields(TrainConfig)}
    unknown = sorted(set(obj) - set(known))
    if unknown:
        raise ConfigError(f"{path}: unknown key '{unknown[0]}' (known keys: {', '.join(sorted(known))})")
    values = {}
    for key, value in obj.items():
        if typing.get_origin(field_types(TrainConfig)[key]) is tuple and isinstance(value, list):
            value = tuple(value)
        values[key] = value
    try:
        return TrainConfig(**values)
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None


def save_config(config, run_dir) -> Path:
    """Write ``<run_dir>/config.json`` atomically (any config with ``to_json()``); returns its path."""
    from ..data.format import atomic_write_text

    path = Path(run_dir) / CONFIG_FILE
    atomic_write_text(path, json.dumps(config.to_json(), indent=2, sort_keys=True) + "\n")
    return path


def load_config(path) -> TrainConfig:
    """Read a config file, or ``<run_dir>/config.json`` when ``path`` is a folder."""
    obj, path = read_config_file(path)
    return config_from_json(obj, path)


def read_config_file(path) -> tuple[Any, Path]:
    """The JSON of a config file (or of ``<run_dir>/config.json``) and the file's path;
    :class:`ConfigError` naming the file when it is missing or not JSON."""
    path = Path(path)
    if path.is_dir():
        path = path / CONFIG_FILE
    if not path.is_file():
        raise ConfigError(f"{path}: config file does not exist")
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"{path}: not valid JSON ({err})") from None
    return obj, path


# -- CLI options --------------------------------------------------------------------------


def click_options(func):
    """Decorate a click command with one option per :class:`TrainConfig` field
    (:func:`nemopose.settings.click_options`).

    Every option defaults to None ("not given"); :func:`cli_overrides` collects the
    given ones. Option names are the field names with dashes (``mesh_type`` is
    ``--mesh``); booleans are ``--x/--no-x`` switches. The help shows the default of a
    run without ``--preset`` (the paper preset) and the other presets' values where they
    differ.
    """
    from ..settings import click_options as generate

    others = {n: p for n, p in PRESETS.items() if n != DEFAULT_PRESET}
    return generate(TrainConfig, PRESETS[DEFAULT_PRESET], others)(func)


def cli_overrides(options: dict) -> dict:
    """The :class:`TrainConfig` fields given on the command line (non-None values)."""
    return given_options(TrainConfig, options)


def apply_overrides(base: TrainConfig, overrides: dict) -> TrainConfig:
    """``base`` with ``overrides`` applied; errors name the field."""
    try:
        return replace(base, **overrides)
    except TypeError as err:
        raise ConfigError(str(err)) from None


class SettingsConflict(ConfigError):
    """The settings of a run are asked for in two ways that disagree (a preset and a
    config file; a preset that does not give the run being resumed). The message names
    the options; ``nemopose train`` reports it as a usage error."""


def resolve_config(run_dir, *, preset: str | None = None, config_file=None, resume: bool = False, overrides=None):
    """The :class:`TrainConfig` of a training run into ``run_dir``, as ``nemopose train``
    resolves it: a base config with ``overrides`` (field -> value) applied.

    The base is ``config_file`` (a saved ``config.json``) when given; with ``resume`` and
    a saved ``<run_dir>/config.json``, that run's settings (a ``preset`` given too must
    give the same run, but for :data:`RESUMABLE_FIELDS`: a job script that always passes
    the same ``--preset`` resumes); otherwise the ``preset`` (default
    :data:`DEFAULT_PRESET`). ``resume`` into a folder without a run starts at step 0 from
    the preset, which then needs ``overrides`` to give ``data``.

    Raises:
        SettingsConflict: ``preset`` and ``config_file`` both given, or a ``preset`` (with
            the overrides) that gives another field than the saved run has; ``resume``
            with other ``epochs`` but no ``max_steps`` while the saved run has one.
        ConfigError: ``resume`` without a saved run and without ``data``; an unknown
            preset; a bad config file or override (naming the file and field); a saved
            config or config file naming a feature extractor of your own (``extractor``)
            that ``overrides`` do not name too (its import would run code from a file).
    """
    saved = Path(run_dir) / CONFIG_FILE
    overrides = dict(overrides or {})
    if preset is not None and config_file is not None:
        raise SettingsConflict("--preset and --config both give the settings to start from; give one of them")
    if preset is not None and preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; known presets: {', '.join(sorted(PRESETS))}")
    if config_file is not None:
        base = load_config(config_file)
        _check_extractor_given(base, overrides, config_file)
    elif resume and saved.is_file():
        base = load_config(saved)
        _check_extractor_given(base, overrides, saved)
        _check_epochs_not_capped(base, overrides, saved)
        if preset is not None:
            _check_preset_gives_the_run(preset, overrides, base, run_dir, saved)
    elif resume and not overrides.get("data"):
        raise ConfigError(
            f"{run_dir} holds no run to resume (no {CONFIG_FILE}); check --out, or pass --data and --category "
            "to start a new run there"
        )
    else:
        base = PRESETS[preset or DEFAULT_PRESET]
    return apply_overrides(base, overrides)


def _check_extractor_given(stored: TrainConfig, overrides: dict, path) -> None:
    """ConfigError when a config file names a feature extractor of your own that the
    command line does not name too: training with it imports its module, which a file
    from someone else (a run folder, a config) must not be able to make nemopose do."""
    if stored.extractor and "extractor" not in overrides:
        raise ConfigError(
            f"{path}: field 'extractor' names a feature extractor of your own, {stored.extractor!r}; training with "
            f"it imports that module and runs its code, so nemopose does it only when told to: give --extractor "
            f"{stored.extractor} too if you trust the file and the module"
        )


def _check_epochs_not_capped(stored: TrainConfig, overrides: dict, path) -> None:
    """SettingsConflict when a resume asks for other ``--epochs`` but the saved run keeps a
    ``--max-steps`` of an earlier resume, which would still stop it (a longer run asked
    for would end at once with nothing to do)."""
    if stored.max_steps and "max_steps" not in overrides and overrides.get("epochs", stored.epochs) != stored.epochs:
        raise SettingsConflict(
            f"--epochs {overrides['epochs']}: the run in {path} keeps max_steps = {stored.max_steps} (--max-steps) "
            f"from an earlier run, which stops it at step {stored.max_steps} whatever --epochs says; give --max-steps "
            "too (0: no limit, train every epoch)"
        )


def _check_preset_gives_the_run(preset: str, overrides: dict, stored: TrainConfig, run_dir, saved: Path) -> None:
    """SettingsConflict unless ``preset`` with ``overrides`` gives the ``stored`` run (but
    for the fields a resume may change), naming the first field that differs."""
    wanted = apply_overrides(PRESETS[preset], overrides)
    changed = [name for name in wanted.changed_fields(stored) if name not in RESUMABLE_FIELDS]
    if changed:
        name = changed[0]
        raise SettingsConflict(
            f"--preset {preset} with these flags gives {name} = {getattr(wanted, name)!r}, but the run in {run_dir} "
            f"has {getattr(stored, name)!r} ({saved}); leave --preset out to continue that run"
        )


#: Fields that may change when a run is resumed (they do not change what a step computes).
RESUMABLE_FIELDS = frozenset(
    {
        "epochs",
        "max_steps",
        "device",
        "deterministic",
        "num_workers",
        "checkpoint_every",
        "checkpoint_epochs",
        "keep_checkpoints",
        "log_every",
        "progress",
        "data",
    }
)

#: The preset of a ``nemopose train`` without ``--preset`` (or ``--config``).
DEFAULT_PRESET = "paper"

PRESETS: dict[str, TrainConfig] = {
    "paper": TrainConfig(
        backbone="resnet50",
        pretrained="imagenet",
        lr=1e-4,
        weight_decay=1e-4,
        batch_size=108,
        epochs=800,
        lr_schedule="constant",
        background_cells="no_vertex",
        vertex_mean="batch",
    ),  # fmt: skip
    # The published release's training (docs/training.md): its network, a step every 10 batches of 108 images
    # with the batches' gradients summed and the banks updated every batch, lr 1e-4 in the first epoch and 2e-5
    # after, per-replica BatchNorm statistics (its DataParallel)
    "release": TrainConfig(
        backbone="resnet50-release",
        pretrained="imagenet",
        lr=1e-4,
        weight_decay=1e-4,
        batch_size=1080,
        accumulation_steps=10,
        accumulate="sum",
        bank_update="chunk",
        epochs=800,
        lr_schedule="step",
        lr_milestones=(1,),
        lr_gamma=0.2,
        batch_norm="local",
        background_cells="no_vertex",
        vertex_mean="batch",
    ),  # fmt: skip
    "gpu-quick": TrainConfig(
        backbone="resnet50",
        pretrained="imagenet",
        batch_size=32,
        epochs=100,
        amp=True,
        amp_dtype="bfloat16",
        checkpoint_every=500,
        background_cells="no_vertex",
        vertex_mean="batch",
    ),  # fmt: skip
    # The paper's ablation "NeMo w/o contrastive" (Table 4): ImageNet ResNet50 features without trained layers
    # after the trunk; one pass over the training images accumulates the banks (the batch only sets the memory)
    "no-contrastive": TrainConfig(
        objective="accumulate",
        backbone="resnet50-upsample",
        pretrained="imagenet",
        feature_dim=1536,
        batch_size=32,
        epochs=1,
        background_cells="no_vertex",
    ),  # fmt: skip
    "cpu-quick": TrainConfig(
        backbone="resnet18",
        pretrained="none",
        batch_size=8,
        epochs=2,
        num_clutter=512,
        num_workers=2,
        checkpoint_every=50,
        log_every=1,
        device="cpu",
    ),
}
