"""Training without contrastive learning: only the feature banks, accumulated over the
training images (``nemopose train --objective accumulate``; the paper's ablation
"NeMo w/o contrastive", Table 4, with the ``resnet50-upsample`` features).

The extractor is not trained: it runs in eval mode (BatchNorm with its running
statistics), without gradients, and no optimiser exists. A run makes ``epochs`` passes
over the training split; each pass is cut into ``ceil(N / batch_size)`` consecutive
batches of its data order (sizes as equal as possible, so every image of the split
counts once per pass; :func:`pass_batches`), each batch into accumulation chunks and
processes as in training (:func:`~nemopose.engine.batches.split_step`). After each step:

* the exact sums ``sum_i f_i(v)`` of each vertex's features over every image ``i`` where it
  is visible, and their counts, grow by the step's (float64, summed over the processes);
  every vertex row seen so far is set to their normalised mean
  (:meth:`~nemopose.model.NeuralMeshModel.set_vertex_means`), the maximum-likelihood
  estimate of the paper's vertex features under unit variances; a vertex never visible
  keeps its initial random row, as in training;
* the step's background features (``num_background`` cells per image, drawn by the
  ``background_cells`` rule) go into the clutter ring oldest first, as in training, in
  global-batch order. Inference's clutter model is the normalised mean of the ring (or
  ``--clutter-centers`` k-means centres of it): the last ``num_clutter`` background
  features of the last pass (those of its last ``num_clutter / num_background`` images, a
  random subset of the split, as the data order is a seeded permutation).

Several passes add up: without augmentation they give the same means (up to rounding);
with ``--augment`` or ``--occluder-patches`` they average over the augmented images. The
learning rate and schedule, ``bank_momentum``, ``vertex_mean``, ``batch_norm``,
``accumulate`` and ``bank_update`` play no part (``vertex_mean`` would not change a
normalised mean anyway). The checkpoints are those of training with ``optimizer`` None
and the sums added (``accumulator``: ``vertex_sums`` (S, Vmax, D) and ``vertex_counts``
(S, Vmax), float64), so ``--resume`` continues exactly, and ``evaluate``, ``infer`` and
``visualize`` read them as any other. ``metrics.jsonl`` logs per step ``loss``, the
maximum-likelihood loss ``1 - mean f . theta`` over the step's visible vertices against
the rows after the step's update, and ``seen``, the share of vertex rows seen so far.
"""

from __future__ import annotations

import logging
import time

import torch

from ..backbones import backbone_spec
from ..model import vertex_cells
from . import distributed as D
from .batches import epoch_order, split_step
from .config import ConfigError, TrainConfig
from .trainer import NonFiniteLossError, Trainer, _phase_clock, _set_rng_state

__all__ = ["AccumulatingTrainer", "PassBatchSampler", "pass_batches"]

log = logging.getLogger(__name__)


def pass_batches(num_samples: int, batch_size: int) -> list[tuple[int, int]]:
    """``[(start, end), ...]``: one pass over ``num_samples`` images cut into
    ``ceil(num_samples / batch_size)`` consecutive batches whose sizes differ by at most one
    (batch ``p`` is ``[p N // P, (p + 1) N // P)``), so that no image is left out."""
    if num_samples < 1 or batch_size < 1:
        raise ValueError(f"need at least one image and a positive batch; got {num_samples}, {batch_size}")
    steps = -(-num_samples // batch_size)
    return [(p * num_samples // steps, (p + 1) * num_samples // steps) for p in range(steps)]


class PassBatchSampler(torch.utils.data.Sampler):
    """Batch sampler of one process for the accumulate mode: for every step in
    ``[start_step, end_step)`` the ``accumulation_steps`` lists of ``(epoch, index)`` keys
    of this process (:func:`~nemopose.engine.batches.split_step`) of that step's batch of
    :func:`pass_batches`, in the data order of the epoch
    (:func:`~nemopose.engine.batches.epoch_order`)."""

    def __init__(self, num_samples, batch_size, accumulation_steps, world_size, rank, seed, start_step, end_step):
        self.num_samples, self.bounds = int(num_samples), pass_batches(num_samples, batch_size)
        self.accumulation_steps, self.world_size, self.rank, self.seed = accumulation_steps, world_size, rank, seed
        self.start_step, self.end_step = int(start_step), int(end_step)
        smallest = min(end - start for start, end in self.bounds)
        split_step(range(smallest), accumulation_steps, world_size, rank)  # validate the sizes now

    def __len__(self) -> int:
        return max(0, self.end_step - self.start_step) * self.accumulation_steps

    def __iter__(self):
        order, order_epoch = None, None
        for step in range(self.start_step, self.end_step):
            epoch, pos = divmod(step, len(self.bounds))
            if epoch != order_epoch:
                order, order_epoch = epoch_order(self.num_samples, self.seed, epoch).tolist(), epoch
            start, end = self.bounds[pos]
            for part in split_step(order[start:end], self.accumulation_steps, self.world_size, self.rank):
                yield [(epoch, i) for i in part]


class AccumulatingTrainer(Trainer):
    """A run of ``objective="accumulate"`` (see the module docstring); built and driven as
    :class:`~nemopose.engine.trainer.Trainer` (``fit``, ``close``, the run folder,
    checkpoints and resume), but its steps only accumulate the feature banks.

    Attributes (besides the trainer's):
        vertex_sums: (S, Vmax, D) float64, per subtype and vertex the sum of its features
            over the images (of every pass so far) where it is visible.
        vertex_counts: (S, Vmax) float64, the number of those images.
    """

    objective = "accumulate"

    def _plan_steps(self, config: TrainConfig, state: dict | None) -> None:
        """As training (the resume checks), but an epoch is a whole pass: ``ceil(N / B)``
        steps (:func:`pass_batches`), whose smallest batch must feed every chunk and process."""
        super()._plan_steps(config, state)
        bounds = pass_batches(self.num_samples, config.batch_size)
        self.steps_per_epoch = len(bounds)
        self.total_steps = config.epochs * self.steps_per_epoch
        if config.max_steps:
            self.total_steps = min(self.total_steps, config.max_steps)
        smallest, world = min(end - start for start, end in bounds), self.ctx.world_size
        if smallest < config.accumulation_steps * world:
            raise ConfigError(
                f"a pass over the {self.num_samples} images in batches of at most {config.batch_size} has a batch of "
                f"{smallest}, fewer than accumulation_steps * processes ({config.accumulation_steps} * {world}); "
                "choose another --batch-size"
            )

    def _build_model(self, config: TrainConfig, state: dict | None) -> None:
        """The extractor (eval mode, no gradients, no DDP wrapper: nothing to synchronise),
        the banks and the sums, new or restored from the checkpoint ``state``; no optimiser."""
        extractor, bank = self._networks(config, state)
        network = backbone_spec(config.backbone).network
        if self.is_main and state is None and not (config.extractor or config.init_from) and network != "upsample":
            log.warning(
                "--objective accumulate trains nothing but the banks, so the layers of %s after its trunk keep their "
                "random start; the ablation 'w/o contrastive' uses --backbone resnet50-upsample (no such layers)",
                config.backbone,
            )
        self.extractor = extractor.to(self.device).eval().requires_grad_(False)
        self.bank = bank.to(self.device)
        self.loss_config = config.loss_config()
        self.optimizer, self.scaler = None, None
        self.amp_dtype = torch.bfloat16 if config.amp_dtype == "bfloat16" else torch.float16
        self.use_amp = self.autocast_enabled(config.amp, self.amp_dtype, "--amp-dtype float16 is faster")
        shape = self.bank.vertex_features.shape
        self.vertex_sums = torch.zeros(shape, dtype=torch.float64, device=self.device)
        self.vertex_counts = torch.zeros(shape[:2], dtype=torch.float64, device=self.device)
        self.restore_clock(state)
        if state is not None:
            self._restore_sums(state)
            if "rng" in state:
                _set_rng_state(state["rng"])
        if self.device.type == "cuda" and not config.deterministic:
            torch.backends.cudnn.benchmark = True
        # no DDP wrapper (no gradient to average): rank 0's weights are copied here instead
        self.model = D.broadcast_module(self.extractor)

    def _restore_sums(self, state: dict) -> None:
        """The sums of the checkpoint ``state`` (its ``accumulator``); CheckpointError naming
        the file and the field when they are missing or of another shape."""
        from .checkpoint import CheckpointError

        where = f"{state.get('path', '<checkpoint>')}: field 'accumulator'"
        sums = state.get("accumulator")
        if not isinstance(sums, dict) or not all(k in sums for k in ("vertex_sums", "vertex_counts")):
            raise CheckpointError(f"{where} is missing (a checkpoint of objective 'accumulate' holds the exact sums)")
        for name in ("vertex_sums", "vertex_counts"):
            mine = getattr(self, name)
            value = sums[name]
            if not isinstance(value, torch.Tensor) or value.shape != mine.shape:
                got = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
                raise CheckpointError(f"{where}.{name}: expected shape {tuple(mine.shape)}; got {got}")
            mine.copy_(value)

    def checkpoint_state(self) -> dict:
        """The trainer's checkpoint (``optimizer`` None) with the exact sums (``accumulator``)."""
        state = super().checkpoint_state()
        state["accumulator"] = {"vertex_sums": self.vertex_sums.cpu(), "vertex_counts": self.vertex_counts.cpu()}
        return state

    #: each step's batch of a pass: :meth:`~nemopose.engine.trainer.Trainer.make_loader` with it
    batch_sampler = PassBatchSampler

    @torch.no_grad()
    def train_step(self, micro_batches: list[dict], step: int, timings: dict | None = None) -> dict:
        """Accumulate step ``step`` (0-based) of this process's micro-batches into the banks.

        Returns ``{'loss', 'seen', 'images'}``: the maximum-likelihood loss ``1 - mean f .
        theta`` over the step's visible vertices (all processes) against the updated rows,
        the share of real vertex rows seen so far, and the step's images.
        Raises:
            NonFiniteLossError: on every process when a feature was not finite (before the
                banks change).
        """
        tick = _phase_clock(timings, self.device)
        self.extractor.eval()
        sums = torch.zeros_like(self.vertex_sums)
        counts = torch.zeros_like(self.vertex_counts)
        background, images = [], 0
        t = time.perf_counter()
        for batch in micro_batches:
            part_sums, part_counts, g = self._features_of(batch)
            t = tick("forward", t)
            vin = part_sums.shape[1]
            sums[:, :vin] += part_sums.double()
            counts[:, :vin] += part_counts.double()
            background.append(D.all_gather_cat(g))  # global order: chunk, then rank
            images += int(batch["image"].shape[0])
        sums, counts = D.all_reduce_sum(sums), D.all_reduce_sum(counts)
        images = int(D.all_reduce_sum(torch.tensor([float(images)], device=self.device)).item())
        background = torch.cat(background)
        if not (bool(torch.isfinite(sums).all()) and bool(torch.isfinite(background).all())):
            raise self._non_finite_features(step)
        self.vertex_sums += sums
        self.vertex_counts += counts
        self.bank.set_vertex_means(self.vertex_sums, self.vertex_counts)
        self.bank.update_clutter(background)
        tick("banks", t)
        similarity = float((sums * self.bank.vertex_features.double()).sum()) / max(1.0, float(counts.sum()))
        valid = self.bank.vertex_valid()
        seen = float(((self.vertex_counts > 0) & valid).sum()) / float(valid.sum())
        return {"loss": 1.0 - similarity, "seen": seen, "images": images}

    def _non_finite_features(self, step: int) -> NonFiniteLossError:
        """The error of a non-finite feature at ``step`` (0-based), naming the last checkpoint."""
        epoch = step // self.steps_per_epoch
        last = f"; the last checkpoint is {self.last_checkpoint}" if self.last_checkpoint else ""
        return NonFiniteLossError(
            f"non-finite features at step {step + 1} (epoch {epoch}); stopping before the banks change{last}",
            step=step + 1,
            epoch=epoch,
        )

    def _features_of(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One micro-batch's feature sums and counts per vertex (:meth:`NeuralMeshModel.vertex_sums`
        of the features at the visible vertices' cells) and its background features (N, D)."""
        dev = self.device
        images = batch["image"].to(dev, non_blocking=True)
        with torch.autocast(device_type=dev.type, dtype=self.amp_dtype, enabled=self.use_amp):
            features = self.model(images)
        features = features.float()
        if not self._features_checked:  # once per run: the extractor's contract
            D.on_every_rank(lambda: self._check_features(features, images))
        bsz, dim, h, w = features.shape
        flat = features.flatten(2).transpose(1, 2)  # (B, h * w, D)
        cells, inside = vertex_cells(batch["vertices_2d"].to(dev), self.loss_config.stride, (h, w))
        visible = batch["visible"].to(dev) & inside
        f_v = torch.gather(flat, 1, cells[..., None].expand(-1, -1, dim))  # (B, V, D)
        part_sums, part_counts = self.bank.vertex_sums(batch["mesh_index"].to(dev), f_v, visible)
        bg = batch["background_cells"].to(dev)
        g = torch.gather(flat, 1, bg.clamp(min=0)[..., None].expand(-1, -1, dim))[bg >= 0]  # (N, D)
        return part_sums, part_counts, g
