"""Speed of the synthetic benchmark generator (``nemopose synth``) on car-size crops.

Prints one JSON object: images per second for 256 x 672 car crops with the default
settings, for training images (one render each) and for test images (one render plus
the three occluded copies, counted as four images), with the given number of workers,
and the CPU seconds one image costs in a single-threaded process (so the rate on two
free cores is known even on a busy machine). The target is at least 1000 images per
two minutes on two cores (8.3 images/s).

    python benchmarks/synth.py [--train 100] [--test 20] [--workers 2] [--cpu 30]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import tempfile
import time
from pathlib import Path


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--train", type=int, default=100, help="training images to make")
    parser.add_argument("--test", type=int, default=20, help="test images to make (each with L1-L3 copies)")
    parser.add_argument("--workers", type=int, default=2, help="rendering processes")
    parser.add_argument(
        "--cpu", type=int, default=30, help="training images for the single-process CPU-time measurement"
    )
    args = parser.parse_args()

    from nemopose.data.synthetic.generate import SynthConfig, generate_synthetic

    result = {
        "benchmark": "synth",
        "category": "car",
        "crop_size": [256, 672],
        "workers": args.workers,
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
    }
    with tempfile.TemporaryDirectory() as tmp:
        # Warm-up: numba kernels loaded from cache, prototypes built (not timed).
        generate_synthetic(
            Path(tmp) / "warm", SynthConfig(categories=("car",), n_train=1, n_test=0), workers=1, progress=False
        )
        # CPU time per image in one single-threaded process: independent of what else runs
        # on the machine; 2 / cpu_seconds is the rate two free cores reach.
        import numba
        import torch

        threads = torch.get_num_threads(), numba.get_num_threads()
        torch.set_num_threads(1)
        numba.set_num_threads(1)
        c0 = time.process_time()
        generate_synthetic(
            Path(tmp) / "cpu",
            SynthConfig(categories=("car",), n_train=args.cpu, n_test=0, seed=1),
            workers=1,
            progress=False,
        )
        cpu_per_image = (time.process_time() - c0) / args.cpu
        torch.set_num_threads(threads[0])
        numba.set_num_threads(threads[1])
        t0 = time.perf_counter()
        r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        generate_synthetic(
            Path(tmp) / "train",
            SynthConfig(categories=("car",), n_train=args.train, n_test=0),
            workers=args.workers,
            progress=False,
        )
        t_train = time.perf_counter() - t0
        r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        worker_cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
        t0 = time.perf_counter()
        generate_synthetic(
            Path(tmp) / "test",
            SynthConfig(categories=("car",), n_train=0, n_test=args.test),
            workers=args.workers,
            progress=False,
        )
        t_test = time.perf_counter() - t0
    train_rate = args.train / t_train if args.train else None
    test_rate = 4 * args.test / t_test if args.test else None
    result.update(
        train_images=args.train,
        train_seconds=round(t_train, 2),
        train_images_per_s=round(train_rate, 2) if train_rate else None,
        test_images=4 * args.test,
        test_seconds=round(t_test, 2),
        test_images_per_s=round(test_rate, 2) if test_rate else None,
        seconds_per_1000_train_images=round(1000 / train_rate, 1) if train_rate else None,
        cpu_seconds_per_train_image=round(cpu_per_image, 4),
        worker_cpu_seconds_per_train_image=round(worker_cpu / args.train, 4)
        if args.train and args.workers > 1
        else None,
        two_free_cores_images_per_s=round(2 / cpu_per_image, 2),
        target_images_per_s=round(1000 / 120, 2),
        note="wall times include starting the worker processes and suffer from other load on the machine; "
        "two_free_cores_images_per_s is 2 / (CPU seconds per image of one single-threaded process); "
        "worker_cpu_seconds_per_train_image also counts the workers' start-up (imports)",
    )
    print(json.dumps(result))


if __name__ == "__main__":
    main()
