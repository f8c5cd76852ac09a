"""DDP for the baselines: ``torchrun --nproc_per_node 2 -m nemopose baseline train``
(gloo, CPU) equals one process.

One step with a global batch of 4 (two images per process), synchronised BatchNorm in
training mode, from the same seeded initialisation. The single process sees the same
four images (the step's batch is split by rank in order), so parameters, BN statistics,
Adam moments (``ddp_checks``) and the logged losses must agree to float tolerance.
"""

import json
import os
import subprocess
import sys

import pytest

from ddp_checks import assert_same_adam_moments, assert_same_weights, free_port
from nemopose.baseline.checkpoint import load_baseline_checkpoint
from nemopose.baseline.config import BaselineConfig
from nemopose.baseline.train import train_baseline
from nemopose.engine.checkpoint import list_checkpoints
from nemopose.engine.toydata import write_toy_dataset

LR = 1e-3


def test_two_gloo_processes_equal_a_single_process_step(tmp_path):
    root = write_toy_dataset(
        tmp_path / "toy", 8, crop_size=(32, 64), category="box", num_subtypes=1, target_vertices=30
    )
    common = ["--mode", "specific", "--category", "box", "--backbone", "resnet18", "--pretrained", "none"]
    common += ["--batch-size", "4", "--max-steps", "1", "--lr", str(LR), "--augment", "photometric", "--device", "cpu"]
    common += ["--num-workers", "0", "--log-every", "1", "--no-progress"]
    port = free_port()
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "1", "--nproc_per_node", "2"]
    cmd += ["--master_addr", "127.0.0.1", "--master_port", str(port), "-m", "nemopose", "baseline", "train"]
    cmd += ["--data", str(root), "--out", str(tmp_path / "ddp"), *common]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]

    config = BaselineConfig(
        data=str(root),
        mode="specific",
        categories=("box",),
        backbone="resnet18",
        pretrained="none",
        batch_size=4,
        max_steps=1,
        lr=LR,
        augment="photometric",
        device="cpu",
        num_workers=0,
        log_every=1,
        progress=False,
    )
    train_baseline(config, tmp_path / "single" / "box")

    (ddp_file,) = list_checkpoints(tmp_path / "ddp" / "box")
    (single_file,) = list_checkpoints(tmp_path / "single" / "box")
    ddp, single = load_baseline_checkpoint(ddp_file), load_baseline_checkpoint(single_file)
    assert ddp["step"] == single["step"] == 1
    assert_same_weights(ddp["model"], single["model"], LR)
    assert_same_adam_moments(ddp["optimizer"], single["optimizer"])

    # only rank 0 wrote the metrics, with the single-process loss of the global batch
    (ddp_line,) = [json.loads(x) for x in (tmp_path / "ddp" / "box" / "metrics.jsonl").read_text().splitlines()]
    (single_line,) = [json.loads(x) for x in (tmp_path / "single" / "box" / "metrics.jsonl").read_text().splitlines()]
    assert ddp_line["loss"] == pytest.approx(single_line["loss"], rel=1e-5)
    for name in ("azimuth", "elevation", "theta"):
        assert ddp_line[f"acc_{name}"] == single_line[f"acc_{name}"]
