"""A trained NeMo model as ``evaluate``, ``visualize`` and ``infer`` use it: loading it onto
a device, its :class:`~nemopose.pose.PoseSolver`, the ground-truth subtype of a record,
the camera of a solved row, and the solver settings that a folder records."""

from __future__ import annotations

from dataclasses import asdict

import torch

from ..geometry import PascalCamera
from .store import EvalError

__all__ = ["load_model", "build_solver", "gt_subtype", "row_camera", "pose_settings_json"]


def load_model(checkpoint, device, trust_extractor: bool | str = False):
    """``(TrainedNeMo, torch.device)``: ``checkpoint`` (a checkpoint file, a run folder or a
    loaded :class:`~nemopose.engine.checkpoint.TrainedNeMo`) on ``device`` ("auto", "cpu",
    "cuda" or a torch device). A loaded model with ``device="auto"`` is solved where its
    weights are. ``trust_extractor``: as
    :func:`~nemopose.engine.checkpoint.load_for_inference` takes it."""
    from ..engine.checkpoint import TrainedNeMo, load_for_inference
    from ..engine.distributed import resolve_device

    if isinstance(checkpoint, TrainedNeMo) and device == "auto":
        extractor = checkpoint.extractor
        weights = next(iter(extractor.parameters()), None) if hasattr(extractor, "parameters") else None
        return checkpoint, weights.device if weights is not None else torch.device("cpu")
    dev = resolve_device(device) if isinstance(device, str) else torch.device(device)
    if isinstance(checkpoint, TrainedNeMo):
        return checkpoint, dev
    return load_for_inference(checkpoint, dev, trust_extractor=trust_extractor), dev


def build_solver(trained, pose_config, device):
    """A :class:`~nemopose.pose.PoseSolver` for a :class:`~nemopose.engine.checkpoint.TrainedNeMo`
    with the settings ``pose_config`` (:class:`~nemopose.pose.PoseConfig`; its
    ``clutter_centers`` clutter vectors from the model's clutter bank, or from each
    subtype's own where the model keeps one per subtype)."""
    from ..model.feature_bank import clutter_centers
    from ..pose import PoseSolver

    bank = trained.mesh_model
    banks = [bank.vertex_bank(s) for s in range(bank.num_subtypes)]
    clutter = None
    if pose_config.clutter and getattr(trained, "clutter_by_subtype", None) is not None:  # one clutter model per mesh
        clutter = torch.stack(
            [clutter_centers(rows, pose_config.clutter_centers) for rows in trained.clutter_by_subtype]
        )
    elif pose_config.clutter:
        clutter = bank.clutter_centers(pose_config.clutter_centers)
    return PoseSolver(trained.meshes, banks, clutter, pose_config, category=trained.category, device=device)


def gt_subtype(cad_index: torch.Tensor, mesh_type: str, num_meshes: int, where: str) -> torch.Tensor:
    """(B,) 0-based mesh index of the records' ground-truth subtype, from their (B,)
    ``cad_index`` (1-based): ``cad_index - 1``, or 0 for a model with one mesh (a single
    cuboid serves every subtype). EvalError naming ``where`` (the records file) when a
    cad_index has no mesh."""
    if mesh_type == "single_cuboid" or num_meshes == 1:
        return torch.zeros_like(cad_index)
    subtype = cad_index - 1
    if int(subtype.max()) >= num_meshes:
        raise EvalError(
            f"{where}: cad_index {int(cad_index.max())} but the checkpoint has {num_meshes} {mesh_type} meshes "
            "(field 'cad_index')"
        )
    return subtype


def row_camera(row: dict, focal, viewport) -> PascalCamera:
    """The camera of a pose row (``azimuth``, ``elevation``, ``theta``, ``distance``,
    ``principal``) with the intrinsics ``focal`` and ``viewport``: batch 1, float64."""
    f64 = lambda v: torch.tensor([float(v)], dtype=torch.float64)  # noqa: E731
    return PascalCamera(
        f64(row["azimuth"]),
        f64(row["elevation"]),
        f64(row["theta"]),
        f64(row["distance"]),
        torch.tensor([row["principal"]], dtype=torch.float64),
        f64(focal),
        f64(viewport),
    )


def pose_settings_json(solver) -> dict:
    """What changes a :class:`~nemopose.pose.PoseSolver`'s predictions, as JSON values: its
    config's fields but the batch size and the clutter vectors (recorded beside this, as
    ``clutter_centers``), and where it computes (``device``: "cpu" or "cuda";
    ``backend``: "numba", float64 CPU kernels, or "torch", a float32 loop). The backends'
    poses differ by up to about 1e-3 rad, so one folder must not mix them."""
    config = solver.config
    settings = {k: v for k, v in asdict(config).items() if k not in ("batch_size", "backend", "clutter_centers")}
    settings["betas"] = list(config.betas)
    settings["device"], settings["backend"] = solver.device.type, solver.backend
    return settings
