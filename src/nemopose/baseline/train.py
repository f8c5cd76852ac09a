"""Training the classification baselines (``nemopose baseline train``).

One optimiser step on a global batch of ``B`` crops: the network scores the bins of
the three angles and the loss is the sum of the three cross-entropies, averaged over
the batch::

    L = (1 / B) sum_i [CE(azimuth_i) + CE(elevation_i) + CE(theta_i)]

Adam with the learning-rate schedule of :func:`nemopose.engine.schedule.learning_rate`.
The conventions are NeMo training's (:mod:`nemopose.engine.trainer`), built from the same
helpers: the data order is :func:`nemopose.engine.batches.epoch_order` of
``(seed, epoch)`` through :class:`~nemopose.engine.batches.StepBatchSampler`, and the
augmentation of a sample is drawn from ``sample_seed(seed, epoch, index)``, so a resumed
run sees exactly the batches it would have seen; the ResNet has no dropout, so model,
optimiser and step restore the run exactly. Checkpoints are written atomically every
``checkpoint_every`` steps, at the end of every ``checkpoint_epochs``-th epoch and at the
end; ``metrics.jsonl`` gets a line every ``log_every`` steps; a tqdm bar shows progress;
a non-finite loss raises :class:`~nemopose.engine.trainer.NonFiniteLossError` before
the optimiser step. Under ``torchrun`` each process takes its part of every batch
(DDP, synchronised BatchNorm) and weights its loss so the step equals the
single-process one.

Several crop sizes (``general``): see :class:`~nemopose.baseline.model.InputLayout`.
"""

from __future__ import annotations

import bisect
import logging
from dataclasses import replace
from pathlib import Path

import torch
import torch.nn.functional as F

from ..engine import distributed as D
from ..engine.augment import photometric_jitter
from ..engine.batches import (
    STREAM_AUGMENT,
    STREAM_OCCLUDE,
    StepBatchSampler,
    occlude_sample,
    sample_seed,
    steps_per_epoch,
)
from ..engine.config import ConfigError
from ..engine.schedule import learning_rate
from ..engine.trainer import (
    METRICS_FILE,
    NonFiniteLossError,
    StepTrainer,
    TrainResult,
    adam_optimizer,
    request_determinism,
    trim_metrics,
)
from .checkpoint import BASELINE_CHECKPOINT_FORMAT, BASELINE_CHECKPOINT_VERSION, load_baseline_checkpoint
from .config import RESUMABLE_FIELDS, BaselineConfig, config_from_json, load_baseline_config, save_baseline_config
from .model import InputLayout, PoseClassifier

__all__ = ["BaselineSamples", "BaselineTrainer", "train_baseline", "train_baselines", "run_name"]

log = logging.getLogger(__name__)


class BaselineSamples(torch.utils.data.Dataset):
    """Training view of one or more :class:`~nemopose.data.PreparedDataset` (opened with
    ``mesh_type=None``), concatenated in the given order.

    ``samples[(epoch, index)]`` (``index`` over the concatenation) is a dict with

    ==================  ==========================================================
    ``image``           (3, Hc, Wc) float in [0, 1]: the crop placed by the layout
                        (augmented when enabled)
    ``labels``          (3,) int64 bins of (azimuth, elevation, theta)
    ``category_index``  int, position of the sample's category in ``datasets``
    ``index``           int, the index over the concatenation
    ==================  ==========================================================
    """

    def __init__(
        self, datasets, layout: InputLayout, bins, seed: int = 0, augment: str = "none", occluder_patches: float = 0.0
    ):
        if augment not in ("none", "photometric"):
            raise ValueError(f"augment must be none or photometric; got {augment!r}")
        self.datasets = list(datasets)
        self.layout, self.bins, self.seed, self.augment = layout, bins, int(seed), augment
        self.occluder_patches = float(occluder_patches)
        self.offsets = [0]
        for d in self.datasets:
            self.offsets.append(self.offsets[-1] + len(d))

    def __len__(self) -> int:
        return self.offsets[-1]

    def locate(self, index: int) -> tuple[int, int]:
        """``(dataset position, index inside it)`` of a concatenated index."""
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        k = bisect.bisect_right(self.offsets, index) - 1
        return k, index - self.offsets[k]

    def augmented_image(self, sample: dict, dataset, local: int, epoch: int, index: int) -> torch.Tensor:
        """The (3, Hc, Wc) crop of ``sample`` (``dataset[local]``) with this sample's occluder
        patches and photometric jitter, each drawn from its own stream of ``(seed, epoch, index)``."""
        image = sample["image"]
        # Patches come from another image of the same category, as for NeMo.
        occluded = occlude_sample(
            image,
            sample["box"],
            dataset,
            local,
            self.occluder_patches,
            sample_seed(self.seed, epoch, index, STREAM_OCCLUDE),
        )
        if occluded is not None:
            image = occluded[0]
        if self.augment == "photometric":
            g = torch.Generator().manual_seed(sample_seed(self.seed, epoch, index, STREAM_AUGMENT))
            image = photometric_jitter(image, g)
        return image

    def __getitem__(self, key) -> dict:
        epoch, index = key
        k, local = self.locate(int(index))
        dataset = self.datasets[k]
        sample = dataset[local]
        image = self.augmented_image(sample, dataset, local, epoch, index)
        pose = [torch.tensor([float(sample[k])], dtype=torch.float64) for k in ("azimuth", "elevation", "theta")]
        labels = self.bins.labels(*pose)[0]
        return {
            "image": self.layout.apply(image, dataset.category),
            "labels": labels,
            "category_index": k,
            "index": int(index),
        }


def _open_datasets(config: BaselineConfig, progress: bool, keypoints: bool = False):
    from ..data import PreparedDataset

    return [
        PreparedDataset(config.data, c, config.split, mesh_type=None, progress=progress, keypoints=keypoints)
        for c in config.categories
    ]


class BaselineTrainer(StepTrainer):
    """Builds a baseline run and trains it (see the module docstring).

    Args:
        config: the run's settings (``categories`` set; one for ``specific``).
        run_dir: the run folder (``config.json``, ``metrics.jsonl``, ``checkpoints/``).
        resume: continue from the latest checkpoint of ``run_dir`` (start fresh when
            there is none); without it ``run_dir`` must not hold checkpoints.

    Raises:
        ConfigError: inconsistent settings, a folder that already holds a run, or a
            resumed run whose settings changed (other than :data:`RESUMABLE_FIELDS`).
        PreparedFormatError: an unknown category or split, malformed data.
    """

    def __init__(self, config: BaselineConfig, run_dir, *, resume: bool = False):
        from ..data.dataset import check_split

        config.check_ready()
        for category in config.categories:  # before the run folder is made
            check_split(config.data, category, config.split)
        self.run_dir = Path(run_dir)
        request_determinism(config.deterministic)  # before any CUDA work
        self.ctx = D.init_distributed(config.device)
        try:
            self._setup(config, resume)
        except BaseException:
            self.close()
            raise

    def _setup(self, config: BaselineConfig, resume: bool) -> None:
        ctx = self.ctx
        self.device, self.is_main = ctx.device, ctx.is_main
        state = self.open_run(config, resume, load_baseline_checkpoint, config_from_json, RESUMABLE_FIELDS)
        self.config = config
        self.bins = config.bins()

        keypoints = config.mode == "starmap"
        datasets = D.on_every_rank(lambda: _open_datasets(config, self.is_main and config.progress, keypoints))
        self.layout = InputLayout.build({d.category: d.image_size for d in datasets}, config.input_scale)
        self.samples = self.make_samples(datasets)
        self.num_samples = len(self.samples)
        if self.num_samples == 0:
            raise ConfigError(f"split {config.split!r} of {', '.join(config.categories)} is empty")
        if state is not None and int(state.get("num_samples", -1)) != self.num_samples:
            raise ConfigError(
                f"cannot resume: the checkpoint was trained on {state.get('num_samples')} images, the split now has "
                f"{self.num_samples}"
            )
        if state is not None and state["layout"] != self.layout.to_json():
            raise ConfigError(
                f"cannot resume: the crop sizes changed (checkpoint {state['layout']}, data now "
                f"{self.layout.to_json()})"
            )
        batch = min(config.batch_size, self.num_samples)
        if batch < ctx.world_size:
            raise ConfigError(
                f"the global batch ({batch} images) must be at least the number of processes ({ctx.world_size})"
            )
        if batch < config.batch_size and self.is_main:
            log.warning(
                "the split has only %d images; using a global batch of %d instead of %d",
                batch,
                batch,
                config.batch_size,
            )
        self.steps_per_epoch = steps_per_epoch(self.num_samples, config.batch_size)
        self.total_steps = config.epochs * self.steps_per_epoch
        if config.max_steps:
            self.total_steps = min(self.total_steps, config.max_steps)

        torch.manual_seed(config.seed)
        pretrained = "none" if state is not None else config.pretrained

        def build_model():
            return self.make_model(pretrained)

        # rank 0 fills the torch hub cache first
        model = D.main_first(build_model) if pretrained == "imagenet" else build_model()
        if state is not None:
            model.load_state_dict(state["model"])
        model = D.convert_batchnorm(model, "sync", ctx).to(self.device)
        self.optimizer = adam_optimizer(model.parameters(), config.lr, config.weight_decay)
        self.restore_clock(state)
        if state is not None:
            self.optimizer.load_state_dict(state["optimizer"])
        self.use_amp = self.autocast_enabled(config.amp, torch.bfloat16, "train the baseline without --amp")
        if self.device.type == "cuda" and not config.deterministic:
            torch.backends.cudnn.benchmark = True
        self.model = D.wrap_ddp(model, ctx)
        self.last_checkpoint = Path(state["path"]) if state is not None else None  # read_run_checkpoint adds it
        self.last_metrics: dict = {}

        def write_config():
            self.run_dir.mkdir(parents=True, exist_ok=True)
            save_baseline_config(config, self.run_dir)
            trim_metrics(self.run_dir / METRICS_FILE, self.step)

        D.on_main(write_config)

    # ------------------------------------------------------------------ what a mode changes
    def make_samples(self, datasets) -> torch.utils.data.Dataset:
        """The training samples of the opened ``datasets`` (``self.layout`` is set)."""
        cfg = self.config
        return BaselineSamples(datasets, self.layout, self.bins, cfg.seed, cfg.augment, cfg.occluder_patches)

    def make_model(self, pretrained: str) -> torch.nn.Module:
        """The network, with ``pretrained`` trunk weights (``'none'`` when resuming)."""
        cfg = self.config
        return PoseClassifier(cfg.backbone, pretrained, self.bins.counts, progress=self.is_main and cfg.progress)

    # ------------------------------------------------------------------ checkpoints
    def checkpoint_state(self) -> dict:
        """The dict a checkpoint holds (see :mod:`nemopose.baseline.checkpoint`)."""
        from .. import __version__

        return {
            "format": BASELINE_CHECKPOINT_FORMAT,
            "version": BASELINE_CHECKPOINT_VERSION,
            "nemopose_version": __version__,
            "config": self.config.to_json(),
            "mode": self.config.mode,
            "categories": list(self.config.categories),
            "layout": self.layout.to_json(),
            "bins": self.bins.to_json(),
            "model": {k: v.detach().cpu() for k, v in D.unwrap(self.model).state_dict().items()},
            "optimizer": self.optimizer.state_dict(),
            "step": self.step,
            "elapsed_s": self.elapsed_s,
            "epoch": self.step // self.steps_per_epoch,
            "steps_per_epoch": self.steps_per_epoch,
            "num_samples": self.num_samples,
        }

    def make_loader(self, start_step: int, end_step: int):
        from ..data import collate

        cfg = self.config
        sampler = StepBatchSampler(
            self.num_samples, cfg.batch_size, 1, self.ctx.world_size, self.ctx.rank, cfg.seed, start_step, end_step
        )
        return torch.utils.data.DataLoader(
            self.samples,
            batch_sampler=sampler,
            num_workers=cfg.num_workers,
            collate_fn=collate,
            pin_memory=self.device.type == "cuda",
        )

    # ------------------------------------------------------------------ one step
    def train_step(self, batch: dict, step: int) -> dict:
        """Optimiser step ``step`` (0-based) on this process's part of the batch.

        Returns ``{'loss', 'loss_azimuth', 'loss_elevation', 'loss_theta', 'acc_azimuth',
        'acc_elevation', 'acc_theta', 'lr', 'images'}`` over the global batch (losses are
        batch means, accuracies the share of crops whose arg-max bin is the true one).
        """
        cfg, dev, world = self.config, self.device, self.ctx.world_size
        # The schedule spans the planned epochs; max_steps only stops early (so a resume
        # with another max_steps keeps the rates).
        lr = learning_rate(cfg, step, self.steps_per_epoch, cfg.epochs * self.steps_per_epoch)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self.model.train()
        images = batch["image"].to(dev, non_blocking=True)
        labels = batch["labels"].to(dev, non_blocking=True)
        n_global = float(D.all_reduce_sum(torch.tensor([float(images.shape[0])], dtype=torch.float64, device=dev)))
        self.optimizer.zero_grad(set_to_none=True)
        with torch.autocast(device_type=dev.type, dtype=torch.bfloat16, enabled=self.use_amp):
            logits = self.model(images)
        sums = []
        for i, name in enumerate(self.bins.NAMES):
            sums.append(F.cross_entropy(logits[name].float(), labels[:, i], reduction="sum"))
        local = torch.stack(sums).sum()
        stats = torch.stack(
            [s.detach().double() for s in sums]
            + [
                (logits[name].detach().argmax(1) == labels[:, i]).sum().double()
                for i, name in enumerate(self.bins.NAMES)
            ]
            + [(~torch.isfinite(local.detach())).double()]
        )
        stats = D.all_reduce_sum(stats)
        epoch = step // self.steps_per_epoch
        if float(stats[-1]) > 0:
            last = f"; the last checkpoint is {self.last_checkpoint}" if self.last_checkpoint else ""
            raise NonFiniteLossError(
                f"non-finite loss at step {step + 1} (epoch {epoch}); stopping before the optimiser step{last}",
                step=step + 1,
                epoch=epoch,
            )
        # DDP averages the gradients over the processes: scale so the result is the
        # gradient of the global batch mean.
        (local * (world / n_global)).backward()
        self.optimizer.step()
        means = [float(v) / n_global for v in stats[:6]]
        out = {"loss": sum(means[:3])}
        for i, name in enumerate(self.bins.NAMES):
            out[f"loss_{name}"] = means[i]
            out[f"acc_{name}"] = means[3 + i]
        out.update(lr=lr, images=int(n_global))
        return out

    # ------------------------------------------------------------------ the loop
    def fit(self) -> TrainResult:
        """Train from the current step to the end (``epochs`` / ``max_steps``)."""
        cats = ",".join(self.config.categories) if self.config.mode == "specific" else ""
        return self.run_steps(f"baseline {self.config.mode} {cats}".strip(), next)


def train_baseline(config: BaselineConfig, run_dir, *, resume: bool = False) -> TrainResult:
    """Train one baseline network (see :class:`BaselineTrainer`)."""
    if config.mode == "starmap":
        from .starmap_train import StarMapTrainer

        trainer = StarMapTrainer(config, run_dir, resume=resume)
    else:
        trainer = BaselineTrainer(config, run_dir, resume=resume)
    try:
        return trainer.fit()
    finally:
        trainer.close()


def run_name(mode: str, category: str | None = None) -> str:
    """The run folder name inside a ``baseline train --out`` folder: ``general``,
    ``starmap``, or a specific network's category."""
    return mode if mode in ("general", "starmap") else str(category)


def train_baselines(
    out_dir, data: str, mode: str, categories=None, *, resume: bool = False, overrides: dict | None = None
) -> list[TrainResult]:
    """Train the baseline networks of ``mode`` into ``out_dir``.

    ``specific``: one network per category, each in ``out_dir/<category>/`` (one after
    the other); ``general``: one network for all categories in ``out_dir/general/``;
    ``starmap``: one StarMap network for all categories in ``out_dir/starmap/``.

    Args:
        data: the prepared dataset folder.
        categories: category names (default: every category of the manifest).
        resume: continue every run from its latest checkpoint (finished runs do nothing).
        overrides: :class:`BaselineConfig` fields to set (e.g. ``{'epochs': 10}``); on
            resume they apply on top of each run's saved ``config.json``.
    Returns:
        one :class:`~nemopose.engine.trainer.TrainResult` per network.
    """
    from ..data import read_manifest

    if mode not in ("specific", "general", "starmap"):
        raise ConfigError(f"mode must be specific, general or starmap; got {mode!r}")
    overrides = dict(overrides or {})
    for key in ("data", "mode", "categories"):
        overrides.pop(key, None)
    names = list(categories or sorted(read_manifest(data).categories))
    groups = [(run_name(mode, c), (c,)) for c in names] if mode == "specific" else [(run_name(mode), tuple(names))]
    results = []
    for name, cats in groups:
        run_dir = Path(out_dir) / name
        saved = run_dir / "config.json"
        base = load_baseline_config(saved) if resume and saved.is_file() else BaselineConfig()
        try:
            config = replace(base, **overrides, data=str(data), mode=mode, categories=cats)
        except TypeError as err:
            raise ConfigError(str(err)) from None
        results.append(train_baseline(config, run_dir, resume=resume))
    return results
