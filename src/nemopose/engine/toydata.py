"""A tiny prepared dataset of coloured boxes, for engine tests, benchmarks and smoke runs.

``write_toy_dataset`` writes a real prepared dataset (``docs/data-format.md``: manifest,
records, PNG images, masks and ``cad`` / ``multi_cuboid`` / ``single_cuboid`` meshes) of
one category whose subtypes are boxes of different proportions. Each box is painted with
a smooth colour field of its CAD-frame position, ``rgb = 0.5 + 0.45 sin(k p + phase)``,
so the appearance around a vertex tells which vertex it is; backgrounds are random
blotchy noise. It is small enough (64 x 64 crops by default) to train a ResNet18 on a
CPU in seconds, and its images carry real annotations (the PASCAL3D+ camera), so
:class:`~nemopose.data.PreparedDataset` projects and z-buffers the vertices exactly as
for real data. With ``keypoints=True`` the boxes' eight corners are the category's 3D
keypoints (``keypoints.json``) and every record holds them in its crop, visible where
the box's z-buffer does not hide them (as ``nemopose synth`` does). It is not a
benchmark: use ``nemopose synth`` for that.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

__all__ = ["write_toy_dataset", "toy_boxes", "corner_names"]


def corner_names() -> list[str]:
    """The toy boxes' keypoints: their corners, ``left`` = CAD +X, ``front`` = -Y, ``top`` = +Z."""
    return [f"{x}_{y}_{z}" for x in ("left", "right") for y in ("front", "back") for z in ("top", "bottom")]


def _corners(lo, hi) -> dict:
    """name -> (3,) corner of the box ``lo``..``hi`` (:func:`corner_names`)."""
    out = {}
    for name in corner_names():
        x, y, z = name.split("_")
        out[name] = np.array(
            [hi[0] if x == "left" else lo[0], lo[1] if y == "front" else hi[1], hi[2] if z == "top" else lo[2]]
        )
    return out


def toy_boxes(num_subtypes: int) -> list[tuple[tuple[float, float, float], tuple[float, float, float]]]:
    """``(box_min, box_max)`` of each subtype: subtype ``s`` is ``(1 + 0.35 s) x 1 x 1/(1 + 0.25 s)``."""
    boxes = []
    for s in range(num_subtypes):
        half = (0.5 * (1.0 + 0.35 * s), 0.5, 0.5 / (1.0 + 0.25 * s))
        boxes.append((tuple(-h for h in half), half))
    return boxes


def _colours(verts_obj: torch.Tensor) -> torch.Tensor:
    k = torch.tensor([3.1, 3.7, 4.3], dtype=verts_obj.dtype)
    phase = torch.tensor([0.3, 1.9, 4.1], dtype=verts_obj.dtype)
    return 0.5 + 0.45 * torch.sin(verts_obj * k + phase)


def _background(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    coarse = rng.random((max(2, h // 8), max(2, w // 8), 3))
    up = np.kron(coarse, np.ones((8, 8, 1)))[:h, :w]
    if up.shape[:2] != (h, w):  # crops that are not multiples of 8
        up = np.pad(up, ((0, h - up.shape[0]), (0, w - up.shape[1]), (0, 0)), mode="edge")
    return 0.15 + 0.7 * (0.7 * up + 0.3 * rng.random((h, w, 3)))


def write_toy_dataset(
    root,
    num_images: int = 8,
    *,
    crop_size: tuple[int, int] = (64, 64),
    num_subtypes: int = 2,
    target_vertices: int = 60,
    category: str = "box",
    seed: int = 0,
    fill: float = 0.6,
    keypoints: bool = False,
) -> Path:
    """Write a toy prepared dataset into ``root`` (split ``train``); returns ``root``.

    Args:
        num_images: images of the split; image ``i`` shows subtype ``i % num_subtypes + 1``.
        crop_size: ``(H, W)``, multiples of 32 for the backbone.
        num_subtypes: boxes of different proportions (:func:`toy_boxes`).
        target_vertices: about how many vertices each cuboid mesh gets.
        fill: the unit box spans about this share of the smaller crop side.
        keypoints: add the boxes' corners as keypoints (module docstring).
    """
    from ..data.format import CategoryInfo, Manifest, write_category_meshes, write_manifest, write_records
    from ..mesh import cuboid_mesh

    root = Path(root)
    h, w = (int(v) for v in crop_size)
    boxes = toy_boxes(num_subtypes)
    cad = [
        cuboid_mesh(torch.tensor(lo, dtype=torch.float64), torch.tensor(hi, dtype=torch.float64), 400)
        for lo, hi in boxes
    ]
    counts = write_category_meshes(root, category, cad, target_vertices)
    viewport = fill * min(h, w) * _DISTANCE / 1.6  # the box diagonal is about 1.6 units
    rng = np.random.default_rng(seed)
    records = []
    for i in range(num_images):
        sub = i % num_subtypes
        corners = _corners(*boxes[sub]) if keypoints else None
        records.append(_toy_record(root / category, f"toy_{i:05d}", sub, cad[sub], corners, rng, (h, w), viewport))
    write_records(root / category / "train" / "records.jsonl", records)
    if keypoints:
        from ..data.keypoints import CategoryKeypoints, write_category_keypoints

        points = {s + 1: {n: tuple(float(v) for v in q) for n, q in _corners(*b).items()} for s, b in enumerate(boxes)}
        write_category_keypoints(root, category, CategoryKeypoints(tuple(corner_names()), points))
    info = CategoryInfo(crop_size=(h, w), num_subtypes=num_subtypes, meshes=counts, splits={"train": len(records)})
    write_manifest(
        root, Manifest(categories={category: info}, created={"tool": "nemopose.engine.toydata", "seed": seed})
    )
    return root


_DISTANCE = 5.0


def _toy_record(category_dir: Path, rid: str, sub: int, mesh, corners, rng, size, viewport: float):
    """Draw a pose from ``rng``, render subtype ``sub``'s box over a random background,
    write the image and mask into ``category_dir/train`` and return the record (with the
    ``corners`` (name -> point) projected as its keypoints, when given)."""
    from ..data.format import Record, save_image, save_mask
    from ..geometry import PascalCamera
    from ..render import render_features

    h, w = size
    azimuth = float(rng.uniform(0.0, 2.0 * math.pi))
    elevation = float(rng.uniform(0.1, 0.6))
    theta = float(rng.uniform(-0.2, 0.2))
    principal = (w / 2 + float(rng.uniform(-0.08, 0.08)) * w, h / 2 + float(rng.uniform(-0.08, 0.08)) * h)
    one = lambda v: torch.tensor([v], dtype=torch.float64)  # noqa: E731
    camera = PascalCamera(
        azimuth=one(azimuth),
        elevation=one(elevation),
        theta=one(theta),
        distance=one(_DISTANCE),
        principal=torch.tensor([principal], dtype=torch.float64),
        focal=1.0,
        viewport=viewport,
    )
    rgb, mask = render_features(mesh.vertices, mesh.faces, _colours(mesh.vertices), camera, (h, w))
    rgb = rgb[0].permute(1, 2, 0).numpy()
    mask = mask[0].numpy()
    image = np.where(mask[..., None], rgb, _background(rng, h, w))
    image = np.clip(image * 255.0 + 0.5, 0, 255).astype(np.uint8)
    ys, xs = np.nonzero(mask)
    box = (
        (float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1))
        if len(xs)
        else (0.0, 0.0, float(w), float(h))
    )
    keypoints = None
    if corners is not None:
        from types import SimpleNamespace

        from ..data.synthetic.keypoints import project_keypoints

        keypoints = project_keypoints(SimpleNamespace(mesh=mesh, keypoints=corners), camera, (h, w))
    record = Record(
        id=rid,
        image=f"train/images/{rid}.png",
        azimuth=azimuth,
        elevation=elevation,
        theta=theta,
        distance=_DISTANCE,
        principal=principal,
        focal=1.0,
        viewport=viewport,
        cad_index=sub + 1,
        box=box,
        object_mask=f"train/masks/{rid}_object.png",
        keypoints=keypoints,
    )
    save_image(category_dir / record.image, image)
    save_mask(category_dir / record.object_mask, mask)
    return record
