"""Training speed: images/s and the share of step time spent outside the backbone (JSON).

For each backbone, a real training step (:meth:`nemopose.engine.trainer.Trainer.train_step`:
backbone forward, contrastive loss against ~1000-vertex banks and a 2560-row clutter
bank, backward, Adam, bank updates) on a toy prepared dataset is compared with a
"backbone only" step (the same forward, a linear stand-in loss, backward, Adam). The
difference is what NeMo adds around the backbone (loss and banks) and should be small.

    python benchmarks/train.py [--backbones resnet18,resnet50] [--batch-size 4]
        [--crop 128x256] [--steps 3] [--device cpu|cuda]

Keys per backbone: ``images_per_s`` (full step), ``step_s`` / ``backbone_only_step_s``
(medians), ``share_outside_backbone`` = 1 - backbone_only / full,
``share_loss_and_banks_forward`` (the loss forward and the bank updates measured inside
the full step, without their share of the backward), ``phases_s`` (median seconds of
forward, loss, backward, optimizer, banks in the full step) and
``inference_images_per_s`` (the backbone's forward as ``evaluate`` runs it: eval mode, no
gradient, float32, same batch). The two kinds of step are
interleaved so that changes of machine load hit both alike.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import tempfile
import time

import torch


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def bench_backbone(name: str, root, args) -> dict:
    from nemopose.engine import TrainConfig
    from nemopose.engine.trainer import Trainer

    h, w = args.crop
    config = TrainConfig(
        data=str(root),
        category="box",
        backbone=name,
        pretrained="none",
        batch_size=args.batch_size,
        epochs=1000,
        num_workers=0,
        device=args.device,
        progress=False,
        amp=args.amp,
        checkpoint_every=0,
        checkpoint_epochs=0,
        remove_near_pix=48.0 * min(h / 256, w / 672),
    )
    with tempfile.TemporaryDirectory() as run_dir:
        trainer = Trainer(config, run_dir)
        device = trainer.device
        loader = iter(trainer.make_loader(0, args.steps + 1))
        batches = [next(loader) for _ in range(args.steps + 1)]

        model, optimizer = trainer.model, trainer.optimizer

        def backbone_only(batch):
            optimizer.zero_grad(set_to_none=True)
            with torch.autocast(device_type=device.type, dtype=trainer.amp_dtype, enabled=trainer.use_amp):
                features = model(batch["image"].to(device))
            upstream = torch.ones_like(features, dtype=torch.float32) / features.numel()
            (features.float() * upstream).sum().backward()
            optimizer.step()

        # Interleaved, so that a change of machine load hits both kinds of step alike.
        full, backbone, phases = [], [], []
        for i, batch in enumerate(batches):
            timings: dict = {}
            _sync(device)
            t0 = time.perf_counter()
            trainer.train_step([batch], i, timings)
            _sync(device)
            t1 = time.perf_counter()
            backbone_only(batch)
            _sync(device)
            t2 = time.perf_counter()
            if i:  # the first round warms up
                full.append(t1 - t0)
                backbone.append(t2 - t1)
                phases.append(timings)
        # feature extraction as evaluate runs it: eval mode, no gradient, float32
        extractor = trainer.extractor
        extractor.eval()
        inference = []
        with torch.no_grad():
            for i, batch in enumerate(batches):
                images = batch["image"].to(device)
                _sync(device)
                t0 = time.perf_counter()
                extractor(images)
                _sync(device)
                if i:
                    inference.append(time.perf_counter() - t0)
        num_vertices = trainer.bank.num_vertices.tolist()
        trainer.close()
    step = statistics.median(full)
    only = statistics.median(backbone)
    return {
        "backbone": name,
        "batch_size": args.batch_size,
        "crop": [h, w],
        "num_vertices": num_vertices,
        "images_per_s": args.batch_size / step,
        "step_s": step,
        "backbone_only_step_s": only,
        "share_outside_backbone": max(0.0, 1.0 - only / step),
        "inference_images_per_s": args.batch_size / statistics.median(inference),
        "share_loss_and_banks_forward": statistics.median((p["loss"] + p["banks"]) / t for p, t in zip(phases, full)),
        "phases_s": {k: statistics.median(p.get(k, 0.0) for p in phases) for k in phases[0]},
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backbones", default="resnet18,resnet50")
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--crop", default="128x256", help="crop H x W (multiples of 32)")
    parser.add_argument("--steps", type=int, default=2, help="timed steps (after one warm-up step)")
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda", "auto"])
    parser.add_argument("--amp", action="store_true", help="bfloat16 autocast (CUDA only)")
    parser.add_argument("--vertices", type=int, default=1000, help="target vertices of the cuboid meshes")
    args = parser.parse_args()
    args.crop = tuple(int(v) for v in args.crop.lower().split("x"))

    from nemopose.engine.toydata import write_toy_dataset

    results = []
    with tempfile.TemporaryDirectory() as data_dir:
        root = write_toy_dataset(
            data_dir,
            max(8, args.batch_size * (args.steps + 1)),
            crop_size=args.crop,
            num_subtypes=2,
            target_vertices=args.vertices,
        )
        for name in args.backbones.split(","):
            results.append(bench_backbone(name.strip(), root, args))
    print(
        json.dumps(
            {
                "benchmark": "train",
                "device": args.device,
                "torch": torch.__version__,
                "threads": torch.get_num_threads(),
                "machine": platform.processor() or platform.machine(),
                "results": results,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
