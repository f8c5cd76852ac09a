"""The NeMo training loop (``nemopose train``).

One optimiser step on a global batch of ``B`` images (``B`` over all processes and
accumulation chunks, see :mod:`nemopose.engine.batches`):

1. for each accumulation chunk ``k``, each process runs the backbone on its part,
   computes :func:`~nemopose.model.contrastive_loss` against the feature banks (which do
   not change during the step, unless ``bank_update="chunk"``: then step 3 follows each
   chunk, as the release updated its banks every batch) and back-propagates its share of
   the global objective (``accumulate="sum"``: each chunk's own mean, gradients summed
   over the chunks, as the release's);
2. the optimiser (Adam) steps once, with the learning rate of the schedule;
3. the vertex features, visibility, subtypes and background features of every
   process and chunk are all-gathered in global-batch order and every process applies
   the same bank update (:meth:`NeuralMeshModel.update_vertices` /
   :meth:`~NeuralMeshModel.update_clutter`), so the banks stay identical everywhere.

The global objective is that of one process on the whole batch::

    L = mean over all visible vertices of the batch (cross-entropy)
      + clutter_reg_weight * mean over all background cells of the batch (g . mean theta)

The loss averages over visible vertices, so plain per-process means would weight an
image by how many vertices its neighbours show. Instead each part ``(k, r)`` weights its
means by its share of the global counts, ``n_vis(k, r) / N_vis`` and
``n_bg(k, r) / N_bg``, which are known before the forward pass (visibility and the
background cells come with the batch); DDP averages gradients over the ``W`` processes,
so each process multiplies its loss by ``W``. With BatchNorm in ``sync`` mode (the
statistics of each chunk span all processes) a step on ``W`` processes equals the
single-process step up to float rounding; ``local`` keeps per-process statistics
(the equality then only holds for BN-free parts), ``frozen`` uses the running statistics.
Accumulation chunks have their own BN statistics, as in any accumulation scheme.

Checkpoints are written by rank 0 every ``checkpoint_every`` steps, at the end of every
``checkpoint_epochs``-th epoch and at the end; ``resume=True`` continues from the latest one exactly: the data order,
background cells and augmentation are functions of ``(seed, epoch, index)``, the
learning rate is a function of the step, and the model, banks, optimiser, scaler and RNG
states are restored.
"""

from __future__ import annotations

import contextlib
import gc
import json
import logging
import math
import os
import random
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import torch
from torch import nn

from ..locks import FolderLock
from ..model import NeuralMeshModel, contrastive_loss
from . import distributed as D
from .batches import StepBatchSampler, TrainingSamples, sample_seed, steps_per_epoch
from .checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    CheckpointError,
    checkpoint_path,
    latest_checkpoint,
    list_checkpoints,
    load_checkpoint,
    prune_checkpoints,
    remove_partial_checkpoints,
    save_checkpoint,
)
from .config import RESUMABLE_FIELDS, ConfigError, TrainConfig, config_from_json, save_config
from .schedule import learning_rate

__all__ = ["NonFiniteLossError", "TrainResult", "Trainer", "train", "METRICS_FILE"]

log = logging.getLogger(__name__)

METRICS_FILE = "metrics.jsonl"
_BANK_SEED_STREAM = 7


class NonFiniteLossError(RuntimeError):
    """The loss of a step was NaN or infinite; ``step`` (1-based) and ``epoch`` name it.
    Raised before the optimiser step, so the model and the last checkpoint stay finite."""

    def __init__(self, message: str, step: int, epoch: int):
        super().__init__(message)
        self.step = step
        self.epoch = epoch


@dataclass
class TrainResult:
    """What :func:`train` returns: the run folder, optimiser steps done, the last
    checkpoint written (None when no step ran) and the last metrics line."""

    run_dir: Path
    step: int
    checkpoint: Path | None
    metrics: dict = field(default_factory=dict)
    is_main: bool = True
    """Whether this process is rank 0 (the one that writes files and reports)."""


def _rng_state() -> dict:
    np_state = np.random.get_state()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "name": np_state[0],
            "keys": torch.from_numpy(np_state[1].astype(np.int64)),
            "pos": int(np_state[2]),
            "has_gauss": int(np_state[3]),
            "gauss": float(np_state[4]),
        },
        "python": random.getstate(),
    }
    if torch.cuda.is_initialized():  # a CPU run on a GPU machine must not start CUDA here
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    if "cuda" in state and torch.cuda.is_initialized() and len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(state["cuda"])


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)


def _pad_rows(x: torch.Tensor, rows: int) -> torch.Tensor:
    """Zero-pad dim 1 of (B, V, ...) to ``rows``."""
    if x.shape[1] == rows:
        return x
    pad = x.new_zeros((x.shape[0], rows - x.shape[1], *x.shape[2:]))
    return torch.cat([x, pad], dim=1)


def _phase_clock(timings: dict | None, device: torch.device) -> Callable[[str, float], float]:
    """``tick(name, since)`` for :meth:`Trainer.train_step`: adds the seconds from ``since``
    to now to ``timings[name]`` (synchronising CUDA first) and returns now; without
    ``timings`` it returns ``since`` and measures nothing."""

    def tick(name: str, since: float) -> float:
        if timings is None:
            return since
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        now = time.perf_counter()
        timings[name] = timings.get(name, 0.0) + now - since
        return now

    return tick


def adam_optimizer(parameters, lr: float, weight_decay: float) -> torch.optim.Adam:
    """torch's Adam (L2 weight decay added to the gradient) with its fused kernel: one
    pass over each tensor instead of several, 12 ms instead of 58 ms for a ResNet18 step
    on 2 CPU cores. The same update rule; the last bits of rounding differ from the
    per-tensor loop."""
    return torch.optim.Adam(parameters, lr=lr, weight_decay=weight_decay, fused=True)


def slow_bfloat16(device: torch.device) -> str | None:
    """Why bfloat16 autocast is slow on ``device``: a GPU below compute capability 8
    (V100, T4, ...) has no native bfloat16, so torch emulates it; None where it is native
    (or not CUDA)."""
    if device.type != "cuda":
        return None
    major, minor = torch.cuda.get_device_capability(device)
    if major >= 8:
        return None
    return f"{torch.cuda.get_device_name(device)} (compute capability {major}.{minor}) has no native bfloat16"


def trim_metrics(path: Path, step: int) -> None:
    """Drop ``metrics.jsonl`` lines of steps after ``step`` (left by a run killed after its
    last checkpoint; the resumed run recomputes them) and a torn last line."""
    if not path.is_file():
        return
    from ..data.format import atomic_write_text

    kept = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:
            continue  # a torn last line
        if isinstance(entry, dict) and int(entry.get("step", 0)) <= step:
            kept.append(line)
    atomic_write_text(path, "".join(line + "\n" for line in kept))


# cuBLAS repeats its results only with a fixed workspace, set before its first call
# (NVIDIA's cuBLAS documentation, "Results reproducibility").
CUBLAS_WORKSPACE_CONFIG = ":4096:8"


def request_determinism(enabled: bool) -> None:
    """Called before a ``deterministic`` run's first CUDA work: fixes cuBLAS's workspace
    (``CUBLAS_WORKSPACE_CONFIG``) unless the environment already sets it."""
    if enabled:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", CUBLAS_WORKSPACE_CONFIG)


@contextlib.contextmanager
def deterministic_algorithms(enabled: bool):
    """Within the block (when ``enabled``): ``torch.use_deterministic_algorithms`` in
    warn-only mode (an op without a deterministic CUDA version warns, naming itself,
    rather than stopping the run) and deterministic, unbenchmarked cuDNN. The previous
    settings are restored afterwards, since they are process-wide."""
    if not enabled:
        yield
        return
    cudnn = torch.backends.cudnn
    saved = (torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled(),
             cudnn.benchmark, cudnn.deterministic)  # fmt: skip
    torch.use_deterministic_algorithms(True, warn_only=True)
    cudnn.benchmark, cudnn.deterministic = False, True
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(saved[0], warn_only=saved[1])
        cudnn.benchmark, cudnn.deterministic = saved[2], saved[3]


class StepTrainer:
    """The step loop and checkpoint writing that NeMo's :class:`Trainer` and the
    baseline's trainer share.

    A subclass sets ``config`` (with ``log_every``, ``checkpoint_every``,
    ``checkpoint_epochs``, ``keep_checkpoints``, ``progress``, ``deterministic``), ``step``,
    ``total_steps``, ``steps_per_epoch``, ``is_main``, ``ctx`` (the process group), ``run_dir``,
    ``last_checkpoint``, ``last_metrics``, and defines ``make_loader(start, end)``,
    ``checkpoint_state()`` and ``train_step(batch, step)``, which returns scalar stats
    with ``images`` and ``loss``.
    """

    step: int = 0
    elapsed_s: float = 0.0
    """Training seconds of the run so far, earlier runs into the folder included."""

    def restore_clock(self, state: dict | None) -> None:
        """``step`` and ``elapsed_s`` from the checkpoint ``state`` resumed (None: a new run)."""
        self.step = int(state["step"]) if state is not None else 0
        self.elapsed_s = float(state["elapsed_s"]) if state is not None else 0.0

    def open_run(self, config, resume: bool, load: Callable[[Path], dict], config_from_json, resumable) -> dict | None:
        """Take the run folder for this run; the checkpoint state to resume from, or None.

        Rank 0 locks ``run_dir`` (:meth:`lock_run_dir`) and deletes the checkpoint writes
        a killed run cut short. Without ``resume`` a folder holding checkpoints is
        refused; with it every rank reads the latest with ``load`` (an unreadable one
        names the earlier checkpoint a resume takes once it is deleted), and its config,
        read back with ``config_from_json``, may differ from ``config`` only in the
        ``resumable`` fields. Every rank must see the latest checkpoint rank 0 sees; when
        any rank fails here, every rank stops.
        """
        D.on_main(self.lock_run_dir)
        latest = latest_checkpoint(self.run_dir)
        # every rank reads the checkpoint itself, so every rank must see the one rank 0 sees
        seen_by_rank0 = D.broadcast_object(latest)
        return D.on_every_rank(
            lambda: self._take_run(latest, seen_by_rank0, config, resume, load, config_from_json, resumable)
        )

    def _take_run(self, latest, seen_by_rank0, config, resume, load, config_from_json, resumable) -> dict | None:
        """:meth:`open_run` on one rank, after the lock (no collectives here)."""
        if latest != seen_by_rank0:
            raise ConfigError(
                f"rank {self.ctx.rank} sees {latest.name if latest else 'no checkpoint'} in {self.run_dir}, rank 0 "
                f"sees "
                f"{seen_by_rank0.name if seen_by_rank0 else 'none'}: the run folder must be on a file system that "
                "every node shares"
            )
        if latest is not None and not resume:
            raise ConfigError(
                f"{self.run_dir} already holds checkpoints ({latest.name}); pass --resume or choose a new --out"
            )
        if self.is_main:
            for partial in remove_partial_checkpoints(self.run_dir):
                log.info("removed %s, a checkpoint write cut short by an earlier run", partial.name)
        if not resume:
            return None
        if latest is None:
            if self.is_main:
                log.info("no checkpoint in %s; starting a new run", self.run_dir)
            return None
        try:
            state = load(latest)
        except CheckpointError as err:
            earlier = list_checkpoints(self.run_dir)[:-1]
            advice = f"delete it to resume from {earlier[-1].name}" if earlier else "delete it to start the run afresh"
            raise CheckpointError(f"{err}; {advice}") from err
        saved = config_from_json(state["config"], f"{latest} (field 'config')")
        changed = [name for name in config.changed_fields(saved) if name not in resumable]
        if changed:
            raise ConfigError(
                f"cannot resume {self.run_dir} with other settings: {', '.join(changed)} "
                f"(saved in {latest.name}: {', '.join(f'{n}={getattr(saved, n)!r}' for n in changed)}; "
                f"now: {', '.join(f'{n}={getattr(config, n)!r}' for n in changed)}, from the flags or the config file "
                f"read, e.g. an edited config.json); only {', '.join(sorted(resumable))} may change"
            )
        return state

    def autocast_enabled(self, amp: bool, dtype: torch.dtype, bfloat16_advice: str) -> bool:
        """Whether to autocast: ``amp`` on CUDA. Rank 0 warns when ``--amp`` is ignored
        (not CUDA) and when bfloat16 is emulated on this GPU (:func:`slow_bfloat16`),
        with ``bfloat16_advice`` on what to do instead."""
        use = bool(amp and self.device.type == "cuda")
        if self.is_main:
            if amp and not use:
                log.warning("--amp is ignored on %s (autocast is used on CUDA only)", self.device)
            slow = slow_bfloat16(self.device) if use and dtype == torch.bfloat16 else None
            if slow:
                log.warning("%s: bfloat16 autocast is emulated there; %s", slow, bfloat16_advice)
        return use

    def save(self) -> Path | None:
        """Write a checkpoint of the current step (rank 0) and prune old ones; the path
        on rank 0, None on the others."""

        def write() -> Path:
            path = save_checkpoint(checkpoint_path(self.run_dir, self.step), self.checkpoint_state())
            prune_checkpoints(self.run_dir, self.config.keep_checkpoints)
            self.last_checkpoint = path
            return path

        return D.on_main(write)

    def run_steps(self, desc: str, next_batch: Callable[[Iterator], object]) -> TrainResult:
        """Train from ``self.step`` to ``self.total_steps``.

        A progress bar; a ``metrics.jsonl`` line every ``log_every`` steps, at every
        epoch end and at the last step (``step``, ``epoch``, the step's stats but
        ``images``, ``images_per_s``, ``elapsed_s``); a checkpoint every
        ``checkpoint_every`` steps, every ``checkpoint_epochs`` epochs and at the end; a
        barrier across processes at the end.

        Args:
            desc: the progress bar's label.
            next_batch: ``next_batch(loader)`` is what ``train_step`` takes.
        """
        from tqdm import tqdm

        cfg = self.config
        start, end = self.step, self.total_steps
        if start >= end:
            if self.is_main:
                log.info("nothing to do: %s is at step %d of %d", self.run_dir, start, end)
            return TrainResult(self.run_dir, self.step, self.last_checkpoint, self.last_metrics, self.is_main)
        spe = self.steps_per_epoch
        loader = iter(self.make_loader(start, end))
        bar = tqdm(
            total=end,
            initial=start,
            unit="step",
            desc=desc,
            disable=not (self.is_main and cfg.progress),
            dynamic_ncols=True,
        )
        metrics_file = open(self.run_dir / METRICS_FILE, "a", encoding="utf-8") if self.is_main else None
        t_start = t_log = time.perf_counter()
        elapsed_before = self.elapsed_s  # a resumed run's clock goes on from its checkpoint's
        images_since_log = 0
        with deterministic_algorithms(cfg.deterministic):
            try:
                for step in range(start, end):
                    stats = dict(self.train_step(next_batch(loader), step))
                    self.step = step + 1
                    self.elapsed_s = elapsed_before + time.perf_counter() - t_start
                    images_since_log += stats.pop("images")
                    epoch_end = self.step % spe == 0
                    if self.step % cfg.log_every == 0 or self.step == end or epoch_end:
                        now = time.perf_counter()
                        rate = images_since_log / max(now - t_log, 1e-9)
                        t_log, images_since_log = now, 0
                        entry = {
                            "step": self.step,
                            "epoch": step // spe,
                            **stats,
                            "images_per_s": rate,
                            "elapsed_s": self.elapsed_s,
                        }
                        self.last_metrics = entry
                        if metrics_file is not None:
                            metrics_file.write(json.dumps(entry) + "\n")
                            metrics_file.flush()
                        bar.set_postfix(loss=f"{stats['loss']:.4f}", img_s=f"{rate:.1f}", refresh=False)
                    bar.update(1)
                    by_steps = cfg.checkpoint_every and self.step % cfg.checkpoint_every == 0
                    by_epochs = epoch_end and cfg.checkpoint_epochs and (self.step // spe) % cfg.checkpoint_epochs == 0
                    if by_steps or by_epochs or self.step == end:
                        self.save()
            finally:
                bar.close()
                if metrics_file is not None:
                    metrics_file.close()
        D.barrier()
        return TrainResult(self.run_dir, self.step, self.last_checkpoint, self.last_metrics, self.is_main)

    def lock_run_dir(self) -> None:
        """Hold the lock of ``run_dir`` (:class:`nemopose.locks.FolderLock`) until
        :meth:`close` (or the process ends), so that a second training into the same
        folder is refused rather than interleaving its checkpoints with this one's; for
        example a rerun while the workers of a killed ``torchrun`` still run. Rank 0
        alone calls it (:meth:`open_run`)."""
        self._lock = FolderLock.acquire(self.run_dir, what="nemopose train", doing="trained into", error=ConfigError)

    def close(self) -> None:
        """Release the run folder's lock and leave the process group if this trainer
        created it (``ctx``). A run folder this run made and left holding nothing but
        the lock (it failed before writing anything) is removed."""
        lock = getattr(self, "_lock", None)
        if lock is not None:
            lock.release()
            self._lock = None
        # The DDP wrapper's reducer holds the process group. Left alive past the group (a
        # failing run's traceback keeps the trainer), it is torn down with the interpreter,
        # where gloo can abort the process at exit; so it goes first.
        model = getattr(self, "model", None)
        if model is not None and D.unwrap(model) is not model:
            self.model = D.unwrap(model)
            del model
            gc.collect()
        D.shutdown_distributed(self.ctx)


def _check_dataset_matches(config: TrainConfig, dataset) -> None:
    """A dataset handed to :class:`Trainer` must be the one ``config`` (and so the run
    folder's ``config.json`` and checkpoints) names; ConfigError naming the field if not."""
    given = {"category": dataset.category, "split": dataset.split, "mesh_type": dataset.mesh_type}
    for name, value in given.items():
        if getattr(config, name) != value:
            raise ConfigError(
                f"the dataset given has {name} {value!r} but the config says {getattr(config, name)!r}; "
                f"set config.{name} to match (it is what the run folder records)"
            )
    if not config.data or Path(config.data).resolve() != Path(dataset.root).resolve():
        raise ConfigError(
            f"the dataset given is under {dataset.root} but config.data is {config.data}; set config.data to match"
        )


class Trainer(StepTrainer):
    """Builds everything a run needs and trains it (see the module docstring).

    Args:
        config: the run's settings.
        run_dir: output folder (``config.json``, ``metrics.jsonl``, ``checkpoints/``).
        resume: continue from the latest checkpoint of ``run_dir`` (start fresh when
            there is none); without it ``run_dir`` must not hold checkpoints.
        dataset: an opened :class:`~nemopose.data.PreparedDataset` to use instead of
            opening ``config.data`` (its meshes and crop size are used); it must be the
            split that ``config`` names (data, category, split, mesh type), which is
            what the run folder records.

    Raises:
        ConfigError: inconsistent settings, a run folder that already holds a run, or
            a resumed run whose settings changed (other than :data:`RESUMABLE_FIELDS`).
    """

    #: The ``TrainConfig.objective`` this class trains (:func:`train` picks the class).
    objective = "contrastive"

    def __init__(self, config: TrainConfig, run_dir, *, resume: bool = False, dataset=None):
        if config.objective != self.objective:
            raise ConfigError(
                f"{type(self).__name__} trains objective {self.objective!r}, the config says {config.objective!r}; "
                "nemopose.engine.train picks the trainer of the config's objective"
            )
        if dataset is None:
            from ..data.dataset import check_split

            config.check_ready()
            check_split(config.data, config.category, config.split, config.mesh_type)  # before the run folder is made
        else:
            _check_dataset_matches(config, dataset)
        self.run_dir = Path(run_dir)
        request_determinism(config.deterministic)  # before any CUDA work
        self.ctx = D.init_distributed(config.device)
        try:
            self._setup(config, resume, dataset)
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ setup
    def _setup(self, config: TrainConfig, resume: bool, dataset) -> None:
        ctx = self.ctx
        self.device = ctx.device
        self.is_main = ctx.is_main
        state = self.open_run(
            config, resume, lambda path: load_checkpoint(path, map_location="cpu"), config_from_json, RESUMABLE_FIELDS
        )
        self.config = config
        self._open_dataset(config, dataset)
        self._plan_steps(config, state)
        self._build_model(config, state)
        self.last_checkpoint = Path(state["path"]) if state is not None else None  # read_run_checkpoint adds it
        self.last_metrics: dict = {}
        self._features_checked = False

        def write_config():
            self.run_dir.mkdir(parents=True, exist_ok=True)
            save_config(config, self.run_dir)
            trim_metrics(self.run_dir / METRICS_FILE, self.step)

        D.on_main(write_config)

    def _open_dataset(self, config: TrainConfig, dataset) -> None:
        """``dataset`` (or the split ``config`` names, opened by rank 0 first so that it
        writes the vertex cache once), its meshes, crop size and sample count."""
        if dataset is None:
            from ..data import PreparedDataset

            progress = self.is_main and config.progress
            dataset = D.main_first(
                lambda: PreparedDataset(
                    config.data, config.category, config.split, mesh_type=config.mesh_type, progress=progress
                )
            )
        self.dataset = dataset
        self.meshes = list(dataset.meshes(dataset.mesh_type))
        self.crop_size = tuple(int(v) for v in dataset.image_size)
        if self.crop_size[0] % 32 or self.crop_size[1] % 32:
            raise ConfigError(
                f"{Path(dataset.root) / 'manifest.json'}: field 'categories.{dataset.category}.crop_size': "
                f"{list(self.crop_size)} is not a multiple of 32 (the backbone's stride)"
            )
        self.num_samples = len(dataset)
        if self.num_samples == 0:
            raise ConfigError(f"split {config.split!r} of {config.category!r} is empty")

    def _plan_steps(self, config: TrainConfig, state: dict | None) -> None:
        """``steps_per_epoch`` and ``total_steps``; ConfigError when the global batch cannot
        be split over the accumulation chunks and processes, or when the checkpoint resumed
        was trained on another number of images."""
        world = self.ctx.world_size
        self.steps_per_epoch = steps_per_epoch(self.num_samples, config.batch_size)
        self.total_steps = config.epochs * self.steps_per_epoch
        if config.max_steps:
            self.total_steps = min(self.total_steps, config.max_steps)
        batch = min(config.batch_size, self.num_samples)
        if batch < config.accumulation_steps * world:
            raise ConfigError(
                f"the global batch ({batch} images) must be at least accumulation_steps * processes "
                f"({config.accumulation_steps} * {world})"
            )
        if batch < config.batch_size and self.is_main:
            log.warning(
                "the split has only %d images; using a global batch of %d instead of %d",
                batch,
                batch,
                config.batch_size,
            )
        if state is not None and (int(state.get("num_samples", -1)) != self.num_samples):
            raise ConfigError(
                f"cannot resume: the checkpoint was trained on {state.get('num_samples')} images, "
                f"the split now has {self.num_samples}"
            )

    def _build_model(self, config: TrainConfig, state: dict | None) -> None:
        """The extractor, banks, optimiser and autocast settings: new, from ``init_from``
        (the backbone) or restored from the checkpoint ``state`` (with the clock and RNG
        states); last the DDP wrapper ``model``."""
        ctx = self.ctx
        extractor, bank = self._networks(config, state)
        extractor = D.convert_batchnorm(extractor, config.batch_norm, ctx).to(self.device)
        self.extractor = extractor
        self.bank = bank.to(self.device)
        self.loss_config = config.loss_config()
        self.optimizer = adam_optimizer(extractor.parameters(), config.lr, config.weight_decay)
        self.amp_dtype = torch.bfloat16 if config.amp_dtype == "bfloat16" else torch.float16
        self.use_amp = self.autocast_enabled(config.amp, self.amp_dtype, "--amp-dtype float16 is faster")
        self.scaler = torch.amp.GradScaler("cuda") if self.use_amp and self.amp_dtype == torch.float16 else None
        self.restore_clock(state)
        if state is not None:
            self.optimizer.load_state_dict(state["optimizer"])
            if self.scaler is not None and state.get("scaler"):
                self.scaler.load_state_dict(state["scaler"])
            if "rng" in state:
                _set_rng_state(state["rng"])
        if self.device.type == "cuda" and not config.deterministic:
            torch.backends.cudnn.benchmark = True
        # With synchronised or frozen BN the buffers agree on every process already.
        self.model = D.wrap_ddp(extractor, ctx, broadcast_buffers=config.batch_norm == "local")

    def _networks(self, config: TrainConfig, state: dict | None) -> tuple[nn.Module, NeuralMeshModel]:
        """The extractor and the banks (on the CPU; ``bank_args`` set): seeded, built, and
        their weights loaded from the checkpoint ``state`` or, for a new run, the backbone's
        from ``init_from``."""
        _seed_everything(config.seed)
        pretrained = "none" if state is not None or config.init_from else config.pretrained

        def build_extractor():
            return config.build_extractor(pretrained, progress=self.is_main and config.progress)

        # rank 0 fills the torch hub cache first; a module of your own (--extractor) may
        # import on one node and not on another, so every rank says how its build went
        extractor = D.main_first(build_extractor) if pretrained == "imagenet" else D.on_every_rank(build_extractor)
        bank_generator = torch.Generator().manual_seed(sample_seed(config.seed, 0, -1, _BANK_SEED_STREAM))
        self.bank_args = dict(
            num_vertices=[m.num_vertices for m in self.meshes],
            feature_dim=config.feature_dim,
            num_clutter=config.num_clutter,
            momentum=config.bank_momentum,
            vertex_mean=config.vertex_mean,
        )
        bank = NeuralMeshModel(**self.bank_args, generator=bank_generator)
        if state is not None:
            extractor.load_state_dict(state["extractor"])
            bank.load_state_dict(state["banks"])
        elif config.init_from:
            self._init_backbone(extractor, config)
        return extractor, bank

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def _init_backbone(extractor: nn.Module, config: TrainConfig) -> None:
        """Load the backbone weights of the checkpoint ``config.init_from`` (fine-tuning)."""
        try:
            source = load_checkpoint(config.init_from, map_location="cpu")
        except CheckpointError as err:
            raise ConfigError(f"--init-from: {err}") from err
        saved = config_from_json(source["config"], f"{source['path']} (field 'config')")
        # a network of your own ignores backbone and decoder_channels
        names = (
            ("extractor", "feature_dim")
            if config.extractor
            else ("backbone", "extractor", "feature_dim", "decoder_channels")
        )
        for name in names:
            if getattr(saved, name) != getattr(config, name):
                raise ConfigError(
                    f"--init-from {source['path']}: its {name} is {getattr(saved, name)!r}, this run's is "
                    f"{getattr(config, name)!r} (field 'config.{name}')"
                )
        extractor.load_state_dict(source["extractor"])

    def _check_features(self, features: torch.Tensor, images: torch.Tensor) -> None:
        """The extractor's output is (B, feature_dim, H / stride, W / stride) unit vectors
        (one device sync, at the first step); ConfigError naming the extractor if not."""
        cfg, stride = self.config, self.loss_config.stride
        name = f"the extractor {cfg.extractor!r}" if cfg.extractor else f"the {cfg.backbone} extractor"
        B, _, H, W = images.shape
        want = (B, cfg.feature_dim, H // stride, W // stride)
        if tuple(features.shape) != want:
            raise ConfigError(
                f"{name} gave features of shape {tuple(features.shape)} for images {tuple(images.shape)}; "
                f"expected {want} (stride {stride}, feature_dim {cfg.feature_dim})"
            )
        # as the solver: zero cells pass, and NaN is left to the non-finite-loss stop
        norms = features.detach().float().norm(dim=1)
        off = ((norms - 1).abs() > 0.05) & (norms > 1e-6) & torch.isfinite(norms)
        if bool(off.any()):
            raise ConfigError(
                f"{name} gave feature vectors of norms in [{float(norms[off].min()):.3g}, "
                f"{float(norms[off].max()):.3g}]; "
                "expected unit vectors (end it with torch.nn.functional.normalize(x, dim=1))"
            )
        self._features_checked = True

    def _set_train_mode(self) -> None:
        self.model.train()
        if self.config.batch_norm == "frozen":
            for m in self.model.modules():
                if isinstance(m, (nn.BatchNorm2d, nn.SyncBatchNorm)):
                    m.eval()

    def checkpoint_state(self) -> dict:
        """The dict a checkpoint holds (see :mod:`nemopose.engine.checkpoint`)."""
        from .. import __version__

        return {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "nemopose_version": __version__,
            "config": self.config.to_json(),
            "category": self.config.category or getattr(self.dataset, "category", ""),
            "mesh_type": self.dataset.mesh_type,
            "crop_size": list(self.crop_size),
            "camera": self.training_camera(),
            "meshes": [{"vertices": m.vertices.detach().cpu(), "faces": m.faces.detach().cpu()} for m in self.meshes],
            "extractor": {k: v.detach().cpu() for k, v in D.unwrap(self.model).state_dict().items()},
            "banks": {k: v.detach().cpu() for k, v in self.bank.state_dict().items()},
            "bank_args": dict(self.bank_args),
            "optimizer": self.optimizer.state_dict() if self.optimizer is not None else None,
            "scaler": self.scaler.state_dict() if self.scaler is not None else None,
            "step": self.step,
            "elapsed_s": self.elapsed_s,
            "epoch": self.step // self.steps_per_epoch,
            "steps_per_epoch": self.steps_per_epoch,
            "num_samples": self.num_samples,
            "rng": _rng_state(),
        }

    def training_camera(self) -> dict | None:
        """``{'focal', 'viewport', 'object_size'}``: the training records' median
        intrinsics and object size (``sqrt`` of the box area, crop pixels), which
        ``infer`` assumes for plain images and uses to frame a given box; None when the
        dataset has no records."""
        records = getattr(self.dataset, "records", None)
        if not records:
            return None
        return {
            "focal": float(np.median([r.focal for r in records])),
            "viewport": float(np.median([r.viewport for r in records])),
            "object_size": float(
                np.median([math.sqrt((r.box[2] - r.box[0]) * (r.box[3] - r.box[1])) for r in records])
            ),
        }

    #: The batch sampler of :meth:`make_loader` (the accumulating trainer's walks whole passes).
    batch_sampler = StepBatchSampler

    def make_loader(self, start_step: int, end_step: int):
        """DataLoader yielding this process's ``accumulation_steps`` micro-batches per step
        (:attr:`batch_sampler`)."""
        from ..data import collate

        cfg = self.config
        samples = TrainingSamples(
            self.dataset,
            cfg.seed,
            cfg.num_background,
            self.loss_config.stride,
            cfg.augment,
            cfg.occluder_patches,
            cfg.background_cells,
            patch_background=cfg.patch_background,
        )
        sampler = self.batch_sampler(
            self.num_samples,
            cfg.batch_size,
            cfg.accumulation_steps,
            self.ctx.world_size,
            self.ctx.rank,
            cfg.seed,
            start_step,
            end_step,
        )
        return torch.utils.data.DataLoader(
            samples,
            batch_sampler=sampler,
            num_workers=cfg.num_workers,
            collate_fn=collate,
            pin_memory=self.device.type == "cuda",
            persistent_workers=False,
        )

    # ------------------------------------------------------------------ one step
    def train_step(self, micro_batches: list[dict], step: int, timings: dict | None = None) -> dict:
        """Run optimiser step ``step`` (0-based) on this process's micro-batches.

        Args:
            micro_batches: ``accumulation_steps`` collated batches of
                :class:`TrainingSamples` (this process's part of each chunk).
            step: the step index (sets the learning rate; names a non-finite loss).
            timings: when given, seconds per phase are added to it (synchronising CUDA):
                ``forward`` (backbone), ``loss``, ``backward``, ``optimizer``, ``banks``.
        Returns:
            ``{'loss', 'contrastive', 'clutter_reg', 'lr', 'images'}`` of the global batch.
        Raises:
            NonFiniteLossError: on every process when any process saw a non-finite loss.
        """
        cfg = self.config
        tick = _phase_clock(timings, self.device)
        # The schedule spans the planned epochs; --max-steps only stops early.
        lr = learning_rate(cfg, step, self.steps_per_epoch, cfg.epochs * self.steps_per_epoch)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self._set_train_mode()
        self.bank.eval()
        counts, chunk_totals, (n_vis, n_bg, n_img) = self._loss_term_counts(micro_batches)

        self.optimizer.zero_grad(set_to_none=True)
        totals = chunk_totals[:, :2].tolist() if cfg.accumulate == "sum" else [(n_vis, n_bg)] * len(micro_batches)
        sums, kept, t = self._forward_backward(micro_batches, counts, totals, tick)
        contrastive, reg, non_finite = D.all_reduce_sum(sums).tolist()
        if non_finite > 0:
            raise self._non_finite_loss(step)
        if self.scaler is not None:
            self.scaler.step(self.optimizer)
            self.scaler.update()
        else:
            self.optimizer.step()
        t = tick("optimizer", t)
        if cfg.bank_update == "step":
            self._update_banks(kept)
        tick("banks", t)
        if cfg.accumulate == "sum":  # reported as the mean of the chunks' losses, comparable across settings
            contrastive, reg = contrastive / len(micro_batches), reg / len(micro_batches)

        return {
            "loss": contrastive + cfg.clutter_reg_weight * reg,
            "contrastive": contrastive,
            "clutter_reg": reg,
            "lr": lr,
            "images": int(n_img),
        }

    def _loss_term_counts(
        self, micro_batches: list[dict]
    ) -> tuple[torch.Tensor, torch.Tensor, tuple[float, float, float]]:
        """``(counts, chunk_totals, (n_vis, n_bg, n_img))``: counts (K, 3) float64, this
        process's visible vertices, background cells and images per micro-batch; chunk_totals
        (K, 3) the same over all processes (each at least 1, the denominators of
        ``accumulate="sum"``); and the global batch's totals (each at least 1), the
        denominators of the loss weights. Counted on the host (the
        batches are still there), so reading a weight is no device sync."""
        local = torch.tensor(
            [
                [float(b["visible"].sum()), float((b["background_cells"] >= 0).sum()), float(b["image"].shape[0])]
                for b in micro_batches
            ],
            dtype=torch.float64,
        )
        # per chunk over all processes: one device sync (in a group)
        per_chunk = D.all_reduce_sum(local.to(self.device)).cpu() if self.ctx.world_size > 1 else local.clone()
        n_vis, n_bg, n_img = (max(1.0, v) for v in per_chunk.sum(0).tolist())
        return local, per_chunk.clamp(min=1.0), (n_vis, n_bg, n_img)

    def _forward_backward(self, micro_batches: list[dict], counts: torch.Tensor, totals: list, tick):
        """Forward and backward of every micro-batch, its loss weighted by its share
        ``counts[k] / totals[k]`` of the terms (``totals[k]``: the visible vertices and
        background cells of the global batch, or of chunk ``k`` with ``accumulate="sum"``;
        times the process count, which DDP's gradient averaging divides out); DDP syncs the
        gradients at the last one; with ``bank_update="chunk"`` the banks are updated after each.

        Returns ``(sums, kept, t)``: sums (3,) float64 on the device, the weighted
        contrastive and regulariser terms of the finite micro-batches and the count of
        non-finite ones (checked once, after the last); kept, per micro-batch, what the bank
        update needs (vertex features, visibility, subtypes, background features); t the
        clock of the last phase (``tick``).
        """
        cfg, dev = self.config, self.device
        world = self.ctx.world_size
        sums = torch.zeros(3, dtype=torch.float64, device=dev)  # weighted contrastive, weighted reg, non-finite
        kept = []
        t = time.perf_counter()
        for k, batch in enumerate(micro_batches):
            images = batch["image"].to(dev, non_blocking=True)
            verts = batch["vertices_2d"].to(dev, non_blocking=True)
            visible = batch["visible"].to(dev, non_blocking=True)
            subtype = batch["mesh_index"].to(dev, non_blocking=True)
            cells = batch["background_cells"].to(dev, non_blocking=True)
            sync = D.no_sync(self.model) if k < len(micro_batches) - 1 else contextlib.nullcontext()
            with sync:
                with torch.autocast(device_type=dev.type, dtype=self.amp_dtype, enabled=self.use_amp):
                    features = self.model(images)
                if not self._features_checked:  # once per run: the extractor's contract (--extractor)
                    D.on_every_rank(lambda: self._check_features(features, images))
                t = tick("forward", t)
                out = contrastive_loss(
                    features.float(), verts, visible, subtype, self.bank, self.loss_config, background_cells=cells
                )
                w_vis = float(counts[k, 0]) / totals[k][0]
                w_bg = float(counts[k, 1]) / totals[k][1]
                loss = (w_vis * out.contrastive + cfg.clutter_reg_weight * w_bg * out.clutter_reg) * world
                t = tick("loss", t)
                (self.scaler.scale(loss) if self.scaler is not None else loss).backward()
                t = tick("backward", t)
            # summed on the device, checked once after the last micro-batch
            finite = torch.isfinite(out.loss.detach())
            zero = torch.zeros((), dtype=torch.float64, device=dev)
            sums[0] += torch.where(finite, w_vis * out.contrastive.detach().double(), zero)
            sums[1] += torch.where(finite, w_bg * out.clutter_reg.detach().double(), zero)
            sums[2] += (~finite).double()
            kept.append((out.vertex_features, out.visible, subtype, out.background_features))
            if cfg.bank_update == "chunk":  # the next chunk's loss sees this chunk's bank update
                self._update_banks(kept[-1:])
        return sums, kept, t

    def _non_finite_loss(self, step: int) -> NonFiniteLossError:
        """The error of a non-finite loss at ``step`` (0-based), naming the last checkpoint."""
        epoch = step // self.steps_per_epoch
        last = f"; the last checkpoint is {self.last_checkpoint}" if self.last_checkpoint else ""
        if self.scaler is not None:  # the scaler guards the backward pass, not the forward
            last += (
                "; float16 autocast can overflow in the forward pass, which bfloat16 (--amp-dtype bfloat16) rarely does"
            )
        return NonFiniteLossError(
            f"non-finite loss at step {step + 1} (epoch {epoch}); stopping before the optimiser step{last}",
            step=step + 1,
            epoch=epoch,
        )

    def _update_banks(self, kept: list) -> None:
        """Bank update from the whole global batch, in global order (chunk, then rank):
        every process applies the same update, so the banks stay identical everywhere."""
        vmax = self.bank.max_vertices
        feats, vis, subs, bgs = [], [], [], []
        for f_v, v, s, g in kept:
            feats.append(D.all_gather_cat(_pad_rows(f_v, vmax)))
            vis.append(D.all_gather_cat(_pad_rows(v, vmax)))
            subs.append(D.all_gather_cat(s))
            bgs.append(D.all_gather_cat(g))
        self.bank.update_vertices(torch.cat(subs), torch.cat(feats), torch.cat(vis))
        self.bank.update_clutter(torch.cat(bgs))

    # ------------------------------------------------------------------ the loop
    def fit(self) -> TrainResult:
        """Train from the current step to the end (``epochs`` / ``max_steps``)."""
        accumulation = self.config.accumulation_steps
        return self.run_steps("train", lambda loader: [next(loader) for _ in range(accumulation)])


def train(config: TrainConfig, run_dir, *, resume: bool = False, dataset=None) -> TrainResult:
    """Train a NeMo model (see :class:`Trainer`); returns a :class:`TrainResult`.

    Under ``torchrun`` every process calls this; rank 0 writes the run folder. With
    ``config.objective == "accumulate"`` the run only accumulates the feature banks
    (:class:`~nemopose.engine.accumulate.AccumulatingTrainer`).
    """
    if config.objective == "accumulate":
        from .accumulate import AccumulatingTrainer as trainer_class
    else:
        trainer_class = Trainer
    trainer = trainer_class(config, run_dir, resume=resume, dataset=dataset)
    try:
        return trainer.fit()
    finally:
        trainer.close()
