"""Renderer speed: median forward and forward+backward milliseconds (JSON on stdout).

The work is NeMo's: a ~1000-vertex cuboid (car-like proportions) with D = 128 unit
features, rendered at 32 x 84 (the car feature map) and 64 x 168, for B = 1 and B = 144
poses; backward takes a random upstream gradient to the features and the pose angles.

    python benchmarks/render.py [--repeats 15] [--backend auto|numba|torch] [--device cpu|cuda]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import torch

from nemopose.geometry import PascalCamera
from nemopose.mesh import cuboid_mesh
from nemopose.render import render_features


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def time_call(fn, repeats, device):
    fn()  # warm-up (numba compilation, caches)
    times = []
    for _ in range(repeats):
        _sync(device)
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return 1000 * statistics.median(times)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--backend", default="auto", choices=["auto", "numba", "torch"])
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    device = torch.device(args.device)
    gen = torch.Generator().manual_seed(0)
    mesh = cuboid_mesh(torch.tensor([-0.25, -0.55, -0.2]), torch.tensor([0.25, 0.55, 0.2]), target_vertices=1000)
    mesh = mesh.to(device)
    features = torch.nn.functional.normalize(torch.randn(mesh.num_vertices, 128, generator=gen), dim=1).to(device)
    results = []
    for B in (1, 144):
        azimuth = (torch.rand(B, generator=gen) * 6.283).to(device)
        elevation = (torch.rand(B, generator=gen) * 0.6).to(device)
        theta = (torch.randn(B, generator=gen) * 0.1).to(device)
        distance = torch.full((B,), 5.0, device=device)
        for H, W in ((32, 84), (64, 168)):
            # a 256 x 672 crop (car) with the object centred, at 1/8 or 1/4 scale
            scale = H / 256
            principal = torch.tensor([336.0, 128.0], device=device)

            def forward(grad=False):
                az = azimuth.clone().requires_grad_(grad)
                feats = features.clone().requires_grad_(grad)
                cam = PascalCamera(az, elevation, theta, distance, principal).scaled(scale)
                out, mask = render_features(mesh.vertices, mesh.faces, feats, cam, (H, W), backend=args.backend)
                if grad:
                    out.backward(upstream)
                return mask

            upstream = torch.randn(B, 128, H, W, generator=gen).to(device)
            coverage = float(forward().float().mean())
            fwd = time_call(lambda: forward(False), args.repeats, device)
            fwd_bwd = time_call(lambda: forward(True), args.repeats, device)
            results.append(
                dict(
                    batch=B,
                    height=H,
                    width=W,
                    forward_ms=round(fwd, 3),
                    forward_backward_ms=round(fwd_bwd, 3),
                    coverage=round(coverage, 3),
                )
            )
    print(
        json.dumps(
            dict(
                benchmark="render",
                backend=args.backend,
                device=str(device),
                torch_threads=torch.get_num_threads(),
                machine=platform.machine(),
                processor=platform.processor(),
                vertices=mesh.num_vertices,
                faces=mesh.num_faces,
                feature_dim=128,
                results=results,
            ),
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
