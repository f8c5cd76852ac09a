"""Pose-solver speed: seconds per image for pose solving alone (JSON on stdout).

The work is NeMo's inference on a car: a 1014-vertex cuboid (the unit cube's 13 x 13
grid per face, scaled to car proportions 0.5 x 1.1 x 0.4), D = 128 unit vertex
features, a 32 x 84 feature map (a 256 x 672 crop at stride 8), the 144 initial poses
and 300 Adam steps. The "image" features are the mesh's own features rendered at a
random pose over a cluttered background, so the optimisation behaves as on real data
(coverage and step count are what cost time). Feature extraction is not included.

Reported per device and batch size: seconds per image (median over repeats, after a
warm-up that compiles the kernels) and the median rotation error as a sanity check.
For reference: the published implementation needs about 8-11 GPU-seconds per image;
the same loop on PyTorch3D's CPU kernels took 47.7 s per image at batch 1 and 39.9 s at
batch 8 on a 2-core machine of the kind this project is built on.

    python benchmarks/pose.py [--devices cpu,cuda] [--batches 1,32] [--repeats 1] [--steps 300] [--translation]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import time

import torch
import torch.nn.functional as F

from nemopose.geometry import PascalCamera, pose_to_rotation, rotation_error
from nemopose.mesh import Mesh, cuboid_mesh
from nemopose.pose import PoseConfig, PoseSolver
from nemopose.render import render_features
from nemopose.render.threads import kernel_threads

CROP = (256, 672)
STRIDE = 8
D = 128


def car_cuboid() -> Mesh:
    cube = cuboid_mesh(torch.tensor([-0.5, -0.5, -0.5]), torch.tensor([0.5, 0.5, 0.5]), target_vertices=1000)
    return Mesh(cube.vertices * torch.tensor([0.5, 1.1, 0.4]), cube.faces)


def scene(mesh, bank, clutter, n, seed, off_centre: bool = False):
    """n feature maps of the mesh at random poses over clutter, and the poses; with
    ``off_centre`` each object's principal point is moved by up to 64 x 32 crop pixels
    from the crop centre (which the solver is told), as ``--translation`` has to find."""
    g = torch.Generator().manual_seed(seed)
    azimuth = torch.rand(n, generator=g, dtype=torch.float64) * 2 * math.pi
    elevation = torch.rand(n, generator=g, dtype=torch.float64) * 0.6 - 0.1
    theta = (torch.rand(n, generator=g, dtype=torch.float64) - 0.5) * 0.4
    distance = 4.6 + 0.8 * torch.rand(n, generator=g, dtype=torch.float64)
    principal = torch.tensor([CROP[1] / 2, CROP[0] / 2], dtype=torch.float64).repeat(n, 1)
    if off_centre:
        principal = principal + (torch.rand(n, 2, generator=g, dtype=torch.float64) * 2 - 1) * torch.tensor(
            [64.0, 32.0]
        )
    camera = PascalCamera(azimuth, elevation, theta, distance, principal)
    h, w = CROP[0] // STRIDE, CROP[1] // STRIDE
    rendered, mask = render_features(
        mesh.vertices.double(), mesh.faces, bank.double(), camera.scaled(1 / STRIDE), (h, w)
    )
    noise = torch.randn(n, D, h, w, generator=g, dtype=torch.float64)
    background = F.normalize(1.5 * clutter[0, :, None, None].double() + 0.6 * noise, dim=1)
    features = torch.where(mask[:, None], F.normalize(rendered, dim=1), background).float()
    return features, (azimuth, elevation, theta), float(mask.float().mean())


def run(device: str, batch: int, repeats: int, steps: int, init_samples: int, translation: bool = False) -> dict:
    dev = torch.device(device)
    g = torch.Generator().manual_seed(0)
    mesh = car_cuboid()
    bank = F.normalize(torch.randn(mesh.num_vertices, D, generator=g), dim=1)
    clutter = F.normalize(torch.randn(1, D, generator=g), dim=1)
    config = PoseConfig(steps=steps, init_samples=init_samples, batch_size=batch, translation=translation)
    solver = PoseSolver([mesh], [bank], clutter, config, category="car", device=dev)
    principal = torch.tensor([CROP[1] / 2, CROP[0] / 2])
    warm, _, _ = scene(mesh, bank, clutter, batch, seed=1, off_centre=translation)
    # warm-up: numba compilation, CUDA context, the cached initial-pose fragments
    solver.solve(warm.to(dev), principal, subtype=torch.zeros(batch, dtype=torch.long), stride=STRIDE)
    times, errors, coverage = [], [], []
    for r in range(repeats):
        features, gt, cov = scene(mesh, bank, clutter, batch, seed=100 + r, off_centre=translation)
        features = features.to(dev)
        if dev.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        result = solver.solve(features, principal, subtype=torch.zeros(batch, dtype=torch.long), stride=STRIDE)
        if dev.type == "cuda":
            torch.cuda.synchronize()
        times.append((time.perf_counter() - t0) / batch)
        R_gt = pose_to_rotation(*gt)
        errors.extend(
            (
                rotation_error(pose_to_rotation(result.azimuth, result.elevation, result.theta), R_gt) * 180 / math.pi
            ).tolist()
        )
        coverage.append(cov)
    return dict(
        device=device,
        device_name=torch.cuda.get_device_name(dev)
        if dev.type == "cuda"
        else platform.processor() or platform.machine(),
        batch=batch,
        seconds_per_image=round(statistics.median(times), 4),
        images_timed=batch * repeats,
        median_error_deg=round(statistics.median(errors), 3),
        mean_coverage=round(statistics.mean(coverage), 3),
    )


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--devices", default="cpu" + (",cuda" if torch.cuda.is_available() else ""))
    parser.add_argument("--batches", default="1,32", help="comma-separated batch sizes (images solved together)")
    parser.add_argument("--repeats", type=int, default=1, help="timed batches per setting")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--init-samples", type=int, default=144)
    parser.add_argument(
        "--translation",
        action="store_true",
        help="also solve the principal point (infer's setting), objects off-centre",
    )
    args = parser.parse_args()
    results = []
    for device in [d for d in args.devices.split(",") if d]:
        for batch in [int(b) for b in args.batches.split(",") if b]:
            results.append(run(device, batch, args.repeats, args.steps, args.init_samples, args.translation))
    mesh = car_cuboid()
    print(
        json.dumps(
            dict(
                benchmark="pose",
                vertices=mesh.num_vertices,
                faces=mesh.num_faces,
                feature_map=[CROP[0] // STRIDE, CROP[1] // STRIDE],
                feature_dim=D,
                init_samples=args.init_samples,
                steps=args.steps,
                translation=args.translation,
                torch=torch.__version__,
                torch_threads=torch.get_num_threads(),
                kernel_threads=kernel_threads(),
                cpu_count=os.cpu_count(),
                results=results,
            ),
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
