"""Deterministic batches for training: data order, per-process split, per-sample randomness.

Everything random about a training sample is a pure function of ``(seed, epoch, index)``
(:func:`sample_seed`), never of a global RNG, a worker or a process:

* the data order of epoch ``e`` is a permutation drawn from ``sample_seed(seed, e, -1)``;
  step ``p`` of the epoch takes its entries ``[p B, (p + 1) B)`` (``B`` the global
  batch; an incomplete last batch is dropped);
* the background cells of a sample (the 5 random non-vertex cells of the loss) and its
  augmentation (photometric; occluder patches, with the other training image they are
  cut from) are drawn from generators seeded by ``(seed, epoch, index)``.

So a resumed run sees exactly the batches it would have seen, and a run on ``W``
processes sees exactly the single-process batches: the global batch of a step is cut
into ``accumulation_steps`` consecutive chunks (:func:`split_step`), each chunk into
``W`` consecutive per-process parts; rank ``r`` loads part ``r`` of every chunk.
"""

from __future__ import annotations

import numpy as np
import torch

from ..model import BACKGROUND_RULES, sample_background_cells, vertex_cells
from .augment import covered_vertices, paste_patches, photometric_jitter

__all__ = [
    "sample_seed",
    "epoch_order",
    "effective_batch_size",
    "steps_per_epoch",
    "split_step",
    "StepBatchSampler",
    "TrainingSamples",
    "STREAM_ORDER",
    "STREAM_BACKGROUND",
    "STREAM_AUGMENT",
    "STREAM_OCCLUDE",
    "occlude_sample",
]

STREAM_ORDER, STREAM_BACKGROUND, STREAM_AUGMENT, STREAM_OCCLUDE = 0, 1, 2, 3


def sample_seed(seed: int, epoch: int, index: int, stream: int) -> int:
    """A 63-bit seed that depends only on its arguments (``index = -1`` for epoch-wide draws)."""
    state = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, int(epoch), int(index) + 1, int(stream)]).generate_state(
        2, np.uint32
    )
    return int((int(state[0]) << 31) ^ int(state[1])) & ((1 << 63) - 1)


def _generator(seed: int) -> torch.Generator:
    g = torch.Generator()
    g.manual_seed(seed)
    return g


def occlude_sample(image: torch.Tensor, box, dataset, index: int, chance: float, seed: int):
    """Occlusion augmentation of sample ``index`` of ``dataset``, or None.

    With probability ``chance`` (drawn from ``seed``), pastes patches cut from another
    sample of ``dataset`` (drawn uniformly from the others; from where it shows the least
    of its object's box) over ``box`` with
    :func:`~nemopose.engine.augment.paste_patches` and returns ``(patched, covered)``
    ((3, H, W) and (H, W) bool); otherwise None.
    """
    if chance <= 0 or len(dataset) < 2:
        return None
    g = _generator(seed)
    if float(torch.rand((), generator=g)) >= chance:
        return None
    other = int(torch.randint(len(dataset) - 1, (), generator=g))
    other += other >= index  # any sample but this one
    source = dataset[other]
    return paste_patches(image, box, source["image"], g, source_box=source["box"])


def epoch_order(num_samples: int, seed: int, epoch: int) -> torch.Tensor:
    """(num_samples,) int64: the dataset indices in the order of epoch ``epoch``."""
    return torch.randperm(num_samples, generator=_generator(sample_seed(seed, epoch, -1, STREAM_ORDER)))


def effective_batch_size(num_samples: int, batch_size: int) -> int:
    """The global batch actually used: ``batch_size``, or the whole split when smaller."""
    if num_samples < 1:
        raise ValueError("the training split is empty")
    return min(int(batch_size), int(num_samples))


def steps_per_epoch(num_samples: int, batch_size: int) -> int:
    """Optimiser steps per epoch (incomplete last batches are dropped)."""
    return num_samples // effective_batch_size(num_samples, batch_size)


def split_step(indices, accumulation_steps: int, world_size: int, rank: int) -> list[list]:
    """This process's share of one global batch, one list per accumulation chunk.

    ``indices`` (length ``B``) is cut into ``accumulation_steps`` consecutive chunks of
    ``B // A`` or ``B // A + 1`` items (chunk ``k`` is ``[k B // A, (k + 1) B // A)``),
    each chunk into ``world_size`` consecutive parts the same way; the result is part
    ``rank`` of every chunk. Every part must be non-empty (``B >= A * W``).
    """
    items = list(indices)
    b, a, w = len(items), int(accumulation_steps), int(world_size)
    if b < a * w:
        raise ValueError(f"a global batch of {b} cannot feed {a} accumulation steps on {w} processes (need >= {a * w})")
    out = []
    for k in range(a):
        chunk = items[k * b // a : (k + 1) * b // a]
        n = len(chunk)
        out.append(chunk[rank * n // w : (rank + 1) * n // w])
    return out


class StepBatchSampler(torch.utils.data.Sampler):
    """Batch sampler of one process: for every step in ``[start_step, end_step)`` it
    yields ``accumulation_steps`` lists of ``(epoch, index)`` keys (this process's part of
    each chunk, see :func:`split_step`), which :class:`TrainingSamples` understands."""

    def __init__(
        self,
        num_samples: int,
        batch_size: int,
        accumulation_steps: int,
        world_size: int,
        rank: int,
        seed: int,
        start_step: int,
        end_step: int,
    ):
        self.num_samples = int(num_samples)
        self.batch = effective_batch_size(num_samples, batch_size)
        self.spe = steps_per_epoch(num_samples, batch_size)
        self.accumulation_steps, self.world_size, self.rank, self.seed = accumulation_steps, world_size, rank, seed
        self.start_step, self.end_step = int(start_step), int(end_step)
        split_step(range(self.batch), accumulation_steps, world_size, rank)  # validate the sizes now

    def __len__(self) -> int:
        return max(0, self.end_step - self.start_step) * self.accumulation_steps

    def __iter__(self):
        order, order_epoch = None, None
        for step in range(self.start_step, self.end_step):
            epoch, pos = divmod(step, self.spe)
            if epoch != order_epoch:
                order, order_epoch = epoch_order(self.num_samples, self.seed, epoch).tolist(), epoch
            batch = order[pos * self.batch : (pos + 1) * self.batch]
            for part in split_step(batch, self.accumulation_steps, self.world_size, self.rank):
                yield [(epoch, i) for i in part]


class TrainingSamples(torch.utils.data.Dataset):
    """Training view of a :class:`~nemopose.data.PreparedDataset` (opened with a mesh type).

    ``samples[(epoch, index)]`` is a dict with

    ==================  ==========================================================
    ``image``           (3, H, W) float in [0, 1] (augmented when enabled)
    ``vertices_2d``     (V, 2) crop pixels of the sample's mesh vertices
    ``visible``         (V,) bool: visible (dataset), inside the feature map and not
                        under an occluder patch of the augmentation
    ``mesh_index``      int, the mesh subtype (bank) of the sample
    ``background_cells``(num_background,) int64 flat feature cells ``i * w + j`` that
                        hold no vertex (``background_rule`` ``no_vertex``; a vertex
                        under an occluder patch does not count) or no visible vertex
                        (``no_visible_vertex``); -1 where none is left
    ``index``           int, the dataset index
    ==================  ==========================================================

    ``visible`` is pre-filtered with the loss's own rule (cell inside the ``H/8 x W/8``
    map), so ``visible.sum()`` is exactly the sample's number of loss terms.
    """

    def __init__(
        self,
        dataset,
        seed: int,
        num_background: int,
        stride: int = 8,
        augment: str = "none",
        occluder_patches: float = 0.0,
        background_rule: str = "no_vertex",
        *,
        patch_background: str = "anywhere",
    ):
        if getattr(dataset, "mesh_type", None) is None:
            raise ValueError("the training dataset must be opened with a mesh_type")
        if augment not in ("none", "photometric"):
            raise ValueError(f"augment must be none or photometric; got {augment!r}")
        if background_rule not in BACKGROUND_RULES:
            raise ValueError(f"background_rule must be one of {BACKGROUND_RULES}; got {background_rule!r}")
        if patch_background not in ("anywhere", "under_patch"):
            raise ValueError(f"patch_background must be anywhere or under_patch; got {patch_background!r}")
        self.background_rule = background_rule
        self.patch_background = patch_background
        self.dataset = dataset
        self.seed, self.num_background, self.stride, self.augment = int(seed), int(num_background), int(stride), augment
        self.occluder_patches = float(occluder_patches)
        h, w = (int(v) for v in dataset.image_size)
        self.map_size = (h // stride, w // stride)

    def __len__(self) -> int:
        return len(self.dataset)

    def _cells_under_patch(self, occupied: torch.Tensor, covered: torch.Tensor, generator) -> torch.Tensor:
        """(num_background,) background cells of a patched image: first free cells that the
        patches cover for at least half of their pixels, then, where there are too few,
        other free cells (-1 where none is left)."""
        share = torch.nn.functional.avg_pool2d(covered[None, None].float(), self.stride)[0, 0]
        h, w = self.map_size
        under = torch.zeros(1, h * w, dtype=torch.bool)
        under[0] = (share[:h, :w] >= 0.5).reshape(-1)
        first = sample_background_cells(occupied | ~under, self.num_background, generator)[0]
        missing = first < 0
        if missing.any():
            taken = occupied.clone()
            taken[0, first[~missing]] = True
            rest = sample_background_cells(taken, int(missing.sum()), generator)[0]
            first = torch.cat([first[~missing], rest])
        return first

    def __getitem__(self, key) -> dict:
        epoch, index = key
        sample = self.dataset[index]
        verts = sample["vertices_2d"].to(torch.float32)
        cells, inside = vertex_cells(verts[None], self.stride, self.map_size)
        visible = sample["visible"].to(torch.bool) & inside[0]
        image = sample["image"]
        occluded = occlude_sample(
            image,
            sample["box"],
            self.dataset,
            index,
            self.occluder_patches,
            sample_seed(self.seed, epoch, index, STREAM_OCCLUDE),
        )
        blocking = inside[0].clone() if self.background_rule == "no_vertex" else visible.clone()
        if occluded is not None:
            image, covered = occluded
            under_patch = covered_vertices(verts, covered)
            visible &= ~under_patch
            blocking &= ~under_patch  # the patch's cells are background, whatever is behind them
        h, w = self.map_size
        occupied = torch.zeros(1, h * w, dtype=torch.bool)
        occupied[0, cells[0][blocking]] = True
        g = _generator(sample_seed(self.seed, epoch, index, STREAM_BACKGROUND))
        if occluded is not None and self.patch_background == "under_patch":
            background = self._cells_under_patch(occupied, occluded[1], g)
        else:
            background = sample_background_cells(occupied, self.num_background, g)[0]
        if self.augment == "photometric":
            image = photometric_jitter(image, _generator(sample_seed(self.seed, epoch, index, STREAM_AUGMENT)))
        return {
            "image": image,
            "vertices_2d": verts,
            "visible": visible,
            "mesh_index": int(sample["mesh_index"]),
            "background_cells": background,
            "index": int(index),
        }
