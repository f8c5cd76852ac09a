"""Training StarMap (``nemopose baseline train --mode starmap``).

The conventions are the classifiers' (:mod:`nemopose.baseline.train`: the same data
order, augmentation seeds, schedule, checkpoints, resume, DDP); what differs is the
input (the crops with their keypoint annotations, ``PreparedDataset(keypoints=True)``),
the network (:class:`~nemopose.baseline.starmap.StarMapNet`) and the loss: per image,
the squared error of the heatmap summed over its cells, plus ``feature_weight`` times the
squared error of the canonical coordinates and depth summed over the cells next to the
visible keypoints (:func:`~nemopose.baseline.starmap.starmap_targets`,
:func:`~nemopose.baseline.starmap.starmap_loss`), averaged over the batch.
"""

from __future__ import annotations

import torch

from ..engine import distributed as D
from ..engine.batches import sample_seed
from ..engine.schedule import learning_rate
from ..engine.trainer import NonFiniteLossError
from .model import InputLayout
from .starmap import (
    STRIDE,
    StarMapNet,
    canonical_axis_scales,
    keypoint_depths,
    keypoint_scale,
    starmap_loss,
    starmap_targets,
)
from .train import BaselineSamples, BaselineTrainer

__all__ = ["StarMapSamples", "StarMapTrainer"]

#: The random stream of the left-right flip (after the engine's streams 0-3, see ``sample_seed``).
STREAM_FLIP = 4


class StarMapSamples(BaselineSamples):
    """Training view of :class:`~nemopose.data.PreparedDataset` opened with
    ``keypoints=True``: ``samples[(epoch, index)]`` is a dict with

    ============  ==================================================================
    ``image``     (3, Hc, Wc) the crop placed by the layout (augmented when enabled)
    ``heatmap``   (Hc / 4, Wc / 4) the StarMap heatmap of the visible keypoints
    ``features``  (4, Hc / 4, Wc / 4) their canonical coordinates and depth (normalised
                  by the category's keypoint scale; the canonical ones by its per-axis
                  scales where ``canonical_scales`` gives them) next to them, 0 elsewhere
    ``mask``      (Hc / 4, Wc / 4) 1 where ``features`` is a target
    ``index``     int, the index over the concatenation
    ============  ==================================================================

    With ``flip``, half of the samples (drawn from ``sample_seed(seed, epoch, index,
    STREAM_FLIP)``) are mirrored left-right: the image and the keypoints' x about the
    crop's centre, the canonical x negated (a left-right symmetric object's mirror image
    is the same object seen from the mirrored view); the depths stay.
    """

    def __init__(
        self, datasets, layout: InputLayout, scales: dict, sigma: float, seed=0, augment="none", patches=0.0,
        radius: float = 1.5, flip: bool = False, canonical_scales: dict | None = None,
    ):  # fmt: skip
        super().__init__(datasets, layout, None, seed, augment, patches)
        self.scales, self.sigma, self.radius, self.flip = dict(scales), float(sigma), float(radius), bool(flip)
        # category -> (3,) scales of the canonical targets (default: the keypoint scale on every axis)
        self.canonical_scales = {
            c: torch.tensor(list((canonical_scales or {}).get(c, (s,) * 3)), dtype=torch.float64)
            for c, s in self.scales.items()
        }

    def __getitem__(self, key) -> dict:
        epoch, index = key
        k, local = self.locate(int(index))
        dataset = self.datasets[k]
        sample = dataset[local]
        image = self.augmented_image(sample, dataset, local, epoch, index)
        category, scale = dataset.category, self.scales[dataset.category]
        points = sample["keypoints_3d"].double()
        pose = [torch.tensor(float(sample[n]), dtype=torch.float64) for n in ("azimuth", "elevation", "theta")]
        depth = keypoint_depths(points, *pose)
        xy = sample["keypoints_2d"].double()
        g = torch.Generator().manual_seed(sample_seed(self.seed, epoch, index, STREAM_FLIP))
        if self.flip and float(torch.rand((), generator=g)) < 0.5:
            image = image.flip(-1)
            xy = torch.stack([image.shape[-1] - xy[:, 0], xy[:, 1]], dim=1)
            points = points * points.new_tensor([-1.0, 1.0, 1.0])
        canvas = self.layout.canvas
        heatmap, features, mask = starmap_targets(
            self.layout.to_canvas(category, xy),
            sample["keypoints_visible"] & sample["keypoints_has_3d"],
            points / self.canonical_scales[category],
            depth / scale,
            (canvas[0] // STRIDE, canvas[1] // STRIDE),
            self.sigma,
            self.radius,
        )
        return {
            "image": self.layout.apply(image, category),
            "heatmap": heatmap,
            "features": features,
            "mask": mask,
            "index": int(index),
        }


class StarMapTrainer(BaselineTrainer):
    """:class:`~nemopose.baseline.train.BaselineTrainer` for StarMap (module docstring);
    the checkpoint adds ``keypoint_scales`` (category -> the scale of its canonical
    coordinates and depths, :func:`~nemopose.baseline.starmap.keypoint_scale`) and
    ``canonical_scales`` (category -> the three scales of the canonical coordinates:
    that scale on every axis, or :func:`~nemopose.baseline.starmap.canonical_axis_scales`
    with ``canonical_scale='per_axis'``)."""

    def make_samples(self, datasets):
        cfg = self.config
        if any(side % 32 for side in self.layout.canvas):
            raise ValueError(f"StarMap's input {self.layout.canvas} must be multiples of 32 (change --input-scale)")
        self.keypoint_scales = {d.category: keypoint_scale(d.keypoints) for d in datasets}
        self.canonical_scales = {
            d.category: canonical_axis_scales(d.keypoints)
            if cfg.canonical_scale == "per_axis"
            else (self.keypoint_scales[d.category],) * 3
            for d in datasets
        }
        return StarMapSamples(
            datasets, self.layout, self.keypoint_scales, cfg.heatmap_sigma, cfg.seed, cfg.augment, cfg.occluder_patches,
            cfg.feature_radius, cfg.flip, self.canonical_scales,
        )  # fmt: skip

    def make_model(self, pretrained: str):
        cfg = self.config
        return StarMapNet(cfg.backbone, pretrained, cfg.head_channels, progress=self.is_main and cfg.progress)

    def checkpoint_state(self) -> dict:
        return {
            **super().checkpoint_state(),
            "keypoint_scales": dict(self.keypoint_scales),
            "canonical_scales": {c: [float(v) for v in s] for c, s in self.canonical_scales.items()},
        }

    def train_step(self, batch: dict, step: int) -> dict:
        """Optimiser step ``step`` on this process's part of the batch; returns ``{'loss',
        'loss_heatmap', 'loss_features', 'lr', 'images'}`` over the global batch."""
        cfg, dev, world = self.config, self.device, self.ctx.world_size
        lr = learning_rate(cfg, step, self.steps_per_epoch, cfg.epochs * self.steps_per_epoch)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self.model.train()
        images = batch["image"].to(dev, non_blocking=True)
        targets = [batch[k].to(dev, non_blocking=True) for k in ("heatmap", "features", "mask")]
        n_local = images.shape[0]
        n_global = float(D.all_reduce_sum(torch.tensor([float(n_local)], dtype=torch.float64, device=dev)))
        self.optimizer.zero_grad(set_to_none=True)
        with torch.autocast(device_type=dev.type, dtype=torch.bfloat16, enabled=self.use_amp):
            output = self.model(images)
        loss, hm_term, feat_term = starmap_loss(output.float(), *targets, cfg.feature_weight)
        # the terms are batch means: sums over the global batch, for the reduction below
        stats = torch.stack([t.detach().double() * n_local for t in (loss, hm_term, feat_term)])
        stats = D.all_reduce_sum(torch.cat([stats, (~torch.isfinite(loss.detach())).double()[None]]))
        if float(stats[-1]) > 0:
            epoch = step // self.steps_per_epoch
            last = f"; the last checkpoint is {self.last_checkpoint}" if self.last_checkpoint else ""
            raise NonFiniteLossError(
                f"non-finite loss at step {step + 1} (epoch {epoch}); stopping before the optimiser step{last}",
                step=step + 1,
                epoch=epoch,
            )
        (loss * (n_local * world / n_global)).backward()  # DDP averages: the gradient of the global mean
        self.optimizer.step()
        loss_mean, hm_mean, feat_mean = (float(v) / n_global for v in stats[:3])
        return {
            "loss": loss_mean,
            "loss_heatmap": hm_mean,
            "loss_features": feat_mean,
            "lr": lr,
            "images": int(n_global),
        }

    def fit(self):
        return self.run_steps(f"starmap {','.join(self.config.categories)}", next)
