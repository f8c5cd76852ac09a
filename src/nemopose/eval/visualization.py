"""``nemopose visualize``: figure panels for images of a prepared split.

``visualize`` runs the solver on chosen images of a prepared split and writes, per
image, the paper's four panels (``figures.py``): input, mesh at the prediction,
occluder localisation and the loss landscape around the ground truth. (Poses of plain
images, ``nemopose infer``: :mod:`nemopose.eval.inference`.)
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from .figures import loss_landscapes, mesh_overlay, occluder_image, predicted_offsets_deg, save_panels
from .nemo import build_solver, gt_subtype, load_model, row_camera
from .store import EvalError, lock_out_dir

log = logging.getLogger(__name__)

__all__ = ["visualize"]


def visualize(
    checkpoint,
    data_root,
    split: str,
    out_dir,
    *,
    ids: Sequence[str] | None = None,
    count: int = 4,
    pose_config=None,
    subtype: str = "given",
    landscape: bool = True,
    step_deg: float = 5.0,
    device: str = "auto",
    progress: bool = False,
    trust_extractor: bool | str = False,
) -> list[Path]:
    """Figure panels for images of a prepared split (``ids``, or the first ``count``;
    all of them, with a note in the log, when the split has fewer).

    ``pose_config``: :class:`~nemopose.pose.PoseConfig` (default: the published settings);
    ``subtype``: "given" (the ground-truth subtype's mesh) or "all" (every mesh tried);
    ``trust_extractor``: as :func:`~nemopose.engine.checkpoint.load_for_inference` takes it.

    Returns the paths written: per image ``<split>-<id>.png`` (2 x 2 figure) and its
    panels ``<split>-<id>_input.png``, ``_mesh.png``, ``_occluder.png``.
    """
    from ..data import PreparedDataset
    from ..pose import PoseConfig

    pose_config = pose_config or PoseConfig()
    trained, dev = load_model(checkpoint, device, trust_extractor)
    solver = build_solver(trained, pose_config, dev)
    dataset = PreparedDataset(data_root, trained.category, split, mesh_type=None)
    index = {r.id: n for n, r in enumerate(dataset.records)}
    if ids:
        missing = [i for i in ids if i not in index]
        if missing:
            raise EvalError(f"{dataset.records_file}: no record with id {missing[0]!r} (field 'id')")
        rows = [index[i] for i in ids]
    else:
        rows = list(range(min(count, len(dataset))))
        if count > len(dataset):
            log.info("%s holds %d images; drawing all of them", dataset.records_file, len(dataset))
    if progress:
        from tqdm import tqdm

        rows = tqdm(rows, desc=f"visualize {split}", unit="img")
    paths = []
    with lock_out_dir(out_dir, "nemopose visualize"):  # one writer per folder, for the whole run
        for n in rows:
            paths += _draw(dataset[n], trained, solver, dev, split, out_dir, subtype, landscape, step_deg, dataset)
    return paths


def _draw(sample: dict, trained, solver, dev, split: str, out_dir, subtype: str, landscape: bool, step_deg, dataset):
    """Solve one sample of ``dataset`` and save its figure panels; returns their paths."""
    with torch.no_grad():
        features = trained.extractor(sample["image"][None].to(dev))
    where = str(dataset.records_file)
    gt_sub = int(gt_subtype(torch.tensor([sample["cad_index"]]), trained.mesh_type, len(trained.meshes), where)[0])
    result = solver.solve(
        features,
        sample["principal"],
        sample["focal"],
        sample["viewport"],
        subtype=torch.tensor([gt_sub]) if subtype == "given" else None,
    )
    pred = result.records()[0]
    image = sample["image"].permute(1, 2, 0).numpy().astype(np.float64)
    camera = row_camera(pred, sample["focal"], sample["viewport"])
    overlay = mesh_overlay(image, trained.meshes[pred["subtype"]], camera)
    occ = occluder_image(result.silhouette[0].numpy(), result.occluder[0].numpy(), image.shape[:2])
    gt = dict(azimuth=sample["azimuth"], elevation=sample["elevation"], theta=sample["theta"])
    scapes = None
    if landscape:
        gt_row = dict(gt, distance=sample["distance"], principal=sample["principal"].tolist())
        scapes = loss_landscapes(
            solver, features[0], row_camera(gt_row, sample["focal"], sample["viewport"]), gt_sub, step_deg=step_deg
        )
    error = math.degrees(float(_error(pred, gt)))
    title = f"{trained.category} {split} {sample['id']}: error {error:.1f} deg, loss {pred['loss']:.3f}"
    # the split in the name: test and test_L1..L3 share their image ids
    stem = f"{split}-{sample['id']}".replace("/", "_")
    return save_panels(out_dir, stem, image, overlay, occ, scapes, predicted_offsets_deg(pred, gt), title)


def _error(pred: dict, gt: dict) -> torch.Tensor:
    from .metrics import pose_errors

    angles = ("azimuth", "elevation", "theta")
    return pose_errors(tuple([pred[a]] for a in angles), tuple([gt[a]] for a in angles))[0]
