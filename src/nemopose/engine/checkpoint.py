"""Checkpoints: atomic writes, finding the latest, and loading a trained model for inference.

A checkpoint (``<run_dir>/checkpoints/step_00001234.pt``, a ``torch.save`` dict of
tensors and plain Python values, read with ``weights_only=True``) holds everything that
training needs to continue exactly and everything inference needs, with nothing else:

======================  ===========================================================
``format``, ``version`` ``'nemopose-checkpoint'``, 1
``config``              the run's :class:`TrainConfig` as JSON-like dict
``category``            str
``mesh_type``           ``'multi_cuboid'``, ``'single_cuboid'`` or ``'cad'``
``crop_size``           ``[H, W]`` of the training crops
``camera``              ``{'focal', 'viewport', 'object_size'}``: the training
                        records' median intrinsics and object size (``sqrt`` of the
                        box area, crop pixels), or None when the training data had
                        no records to measure (a dataset of your own)
``meshes``              list of ``{'vertices': (V, 3) float, 'faces': (F, 3) int64}``,
                        one per subtype (bank), in subtype order
``extractor``           ``FeatureExtractor`` state dict
``banks``               ``NeuralMeshModel`` state dict; ``bank_args`` its constructor
                        arguments
``optimizer``           Adam state dict (None for ``objective="accumulate"``, which
                        has no optimiser but ``accumulator``, its exact feature sums:
                        :mod:`nemopose.engine.accumulate`); ``scaler``: GradScaler
                        state dict or None
``step``                optimiser steps done; ``epoch``: epoch of the next step;
                        ``steps_per_epoch``, ``num_samples``: the data order it assumes
``rng``                 torch / CUDA / numpy / python RNG states of rank 0
``nemopose_version``    str
``tensor_sha256``       ``{field path: sha256}`` of every tensor above, written by
                        :func:`save_checkpoint` and checked when the file is read
======================  ===========================================================

Read back, a checkpoint must match its checksums, and a model's weights, feature banks
and meshes must be finite and its bank rows unit vectors (:func:`check_model_tensors`):
a corrupt file is refused naming the tensor, never turned into predictions.

Writes go to a temporary file in the same folder, then ``os.replace`` (atomic on POSIX),
so a killed run leaves either the old or the new checkpoint, never a torn one.
"""

from __future__ import annotations

import errno
import logging
import math
import re
import shutil
import zipfile
from dataclasses import dataclass
from pathlib import Path

import torch

from ..atomic import atomic_file
from ..settings import name_problem

__all__ = [
    "DIGESTS_FIELD",
    "tensor_digests",
    "check_tensor_digests",
    "check_model_tensors",
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "CheckpointError",
    "TrainedNeMo",
    "checkpoint_dir",
    "checkpoint_path",
    "list_checkpoints",
    "latest_checkpoint",
    "save_checkpoint",
    "load_checkpoint",
    "prune_checkpoints",
    "remove_partial_checkpoints",
    "load_for_inference",
    "read_checkpoint_file",
    "torch_archive_problem",
    "resolve_checkpoint",
    "check_extractor_trusted",
    "weights_sha256",
]

CHECKPOINT_FORMAT = "nemopose-checkpoint"
CHECKPOINT_VERSION = 1
#: The field holding the sha256 of each tensor of a checkpoint (:func:`tensor_digests`).
DIGESTS_FIELD = "tensor_sha256"
_NAME = re.compile(r"^step_(\d{8,})\.pt$")
_REQUIRED = (
    "config",
    "category",
    "mesh_type",
    "crop_size",
    "camera",
    "meshes",
    "extractor",
    "banks",
    "bank_args",
    "step",
)


log = logging.getLogger(__name__)


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable or malformed; the message names the file."""


def checkpoint_dir(run_dir) -> Path:
    return Path(run_dir) / "checkpoints"


def checkpoint_path(run_dir, step: int) -> Path:
    """``<run_dir>/checkpoints/step_<step, 8 digits>.pt``."""
    return checkpoint_dir(run_dir) / f"step_{int(step):08d}.pt"


def list_checkpoints(run_dir) -> list[Path]:
    """The checkpoints of a run, oldest (lowest step) first; temporary files are ignored."""
    folder = checkpoint_dir(run_dir)
    if not folder.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in folder.iterdir() if (m := _NAME.match(p.name)) and p.is_file()]
    return [p for _, p in sorted(found)]


def latest_checkpoint(run_dir) -> Path | None:
    """The checkpoint with the highest step in ``run_dir``, or None when there is none."""
    found = list_checkpoints(run_dir)
    return found[-1] if found else None


def tensor_digests(state: dict) -> dict[str, str]:
    """sha256 of every tensor of a checkpoint state (dtype, shape and bytes), by its field
    path (``extractor.layer1.0.conv1.weight``, ``meshes[0].vertices``, ...); the state's
    own ``tensor_sha256`` field is left out."""
    return {name: _tensor_sha256(t) for name, t in _tensors({k: v for k, v in state.items() if k != DIGESTS_FIELD})}


def _tensors(value, prefix: str = ""):
    """``(field path, tensor)`` of every tensor inside nested dicts, lists and tuples."""
    if isinstance(value, torch.Tensor):
        yield prefix, value
    elif isinstance(value, dict):
        for key, item in value.items():
            yield from _tensors(item, f"{prefix}.{key}" if prefix else str(key))
    elif isinstance(value, (list, tuple)):
        for k, item in enumerate(value):
            yield from _tensors(item, f"{prefix}[{k}]")


def _tensor_sha256(tensor: torch.Tensor) -> str:
    import hashlib

    value = tensor.detach().cpu().contiguous()
    digest = hashlib.sha256(f"{value.dtype}|{tuple(value.shape)}|".encode())
    digest.update(value.reshape(-1).view(torch.uint8).numpy())  # bit for bit, bfloat16 too
    return digest.hexdigest()


def check_tensor_digests(state: dict, path) -> None:
    """CheckpointError naming the first tensor whose bytes differ from the sha256 written
    with it (a corrupt file: a flipped bit, a bad copy), or that is missing or new. A
    checkpoint written without checksums (by an older nemopose) is accepted with a warning."""
    written = state.get(DIGESTS_FIELD)
    if written is None:
        log.warning("%s: written without checksums of its tensors (an older nemopose?): corruption goes unseen", path)
        return
    if not isinstance(written, dict):
        raise CheckpointError(f"{path}: field '{DIGESTS_FIELD}' must be an object of sha256 digests")
    found = tensor_digests(state)
    for name, digest in found.items():
        if name not in written:
            raise CheckpointError(f"{path}: tensor '{name}' has no checksum in field '{DIGESTS_FIELD}' (edited?)")
        if written[name] != digest:
            raise CheckpointError(
                f"{path}: tensor '{name}' differs from the checksum written with it: the file is corrupt (its bytes "
                "changed after it was saved); use another copy or checkpoint"
            )
    missing = sorted(set(written) - set(found))
    if missing:
        raise CheckpointError(f"{path}: tensor '{missing[0]}', saved with the file, is missing from it (edited?)")


def save_checkpoint(path, state: dict) -> Path:
    """Write ``state`` with ``torch.save`` to ``path`` atomically (temporary file
    ``.<name>.*.tmp``, fsync, ``os.replace``); the folder is created when missing.
    The state is saved with the sha256 of each of its tensors (field ``tensor_sha256``:
    :func:`tensor_digests`), which loading checks (:func:`check_tensor_digests`).
    Returns ``path``. Ctrl-C while writing raises KeyboardInterrupt, not the error that
    torch's zip writer then raises on closing the cut-short file; a full disk raises
    ``OSError(ENOSPC)`` naming the file, where torch reports only a position mismatch."""
    path = Path(path)
    state = {**state, DIGESTS_FIELD: tensor_digests(state)}
    try:
        with atomic_file(path, "wb", fsync=True) as f:
            torch.save(state, f)
    except BaseException as err:
        cause = err
        while cause is not None and not isinstance(cause, (KeyboardInterrupt, OSError)):
            cause = cause.__context__
        if isinstance(cause, KeyboardInterrupt) and cause is not err:
            raise KeyboardInterrupt from None
        if isinstance(err, RuntimeError) and isinstance(cause, OSError):  # torch's writer hid the system's error
            raise OSError(cause.errno, f"cannot write the checkpoint {path}: {cause.strerror or cause}") from err
        if isinstance(err, RuntimeError) and _disk_nearly_full(path.parent):
            raise OSError(
                errno.ENOSPC, f"cannot write the checkpoint {path}: no space left on the device ({err})"
            ) from err
        if isinstance(err, OSError) and err.filename is None:  # flush / fsync: no path in the message
            raise OSError(err.errno, f"cannot write the checkpoint {path}: {err.strerror or err}") from err
        raise
    return path


def _disk_nearly_full(folder: Path) -> bool:
    """Whether the file system of ``folder`` has less than 1 MiB free (torch's zip writer
    reports a full disk as a RuntimeError about file positions)."""
    try:
        return shutil.disk_usage(folder).free < 2**20
    except OSError:
        return False


def weights_sha256(*modules) -> str:
    """sha256 over the state dicts of ``modules`` (names, dtypes, shapes and values, in
    order): which weights made a set of predictions, whatever file they came from."""
    import hashlib

    digest = hashlib.sha256()
    for module in modules:
        if not hasattr(module, "state_dict"):  # a plain callable (an extractor of your own) holds no weights to hash
            digest.update(f"<{type(module).__qualname__}>".encode())
            continue
        for name, tensor in module.state_dict().items():
            value = tensor.detach().cpu().contiguous()
            digest.update(f"{name}|{value.dtype}|{tuple(value.shape)}|".encode())
            digest.update(value.reshape(-1).view(torch.uint8).numpy().tobytes())  # bit for bit, bfloat16 too
    return digest.hexdigest()


def remove_partial_checkpoints(run_dir) -> list[Path]:
    """Delete the temporary files of checkpoint writes that a killed run left in
    ``<run_dir>/checkpoints`` (``.step_*.pt.*.tmp``); returns them. Only for the one
    process that trains into ``run_dir``, when it starts: a running writer's file looks
    the same."""
    folder = checkpoint_dir(run_dir)
    if not folder.is_dir():
        return []
    doomed = sorted(p for p in folder.glob(".step_*.pt.*.tmp") if p.is_file())
    for p in doomed:
        p.unlink(missing_ok=True)
    return doomed


def prune_checkpoints(run_dir, keep: int) -> list[Path]:
    """Delete all but the ``keep`` newest checkpoints; returns the deleted paths."""
    found = list_checkpoints(run_dir)
    doomed = found[: max(0, len(found) - max(1, int(keep)))]
    for p in doomed:
        p.unlink(missing_ok=True)
    return doomed


def resolve_checkpoint(path_or_run_dir) -> Path:
    """A checkpoint file itself, or the latest checkpoint of a run directory."""
    path = Path(path_or_run_dir)
    if path.is_dir():
        latest = latest_checkpoint(path)
        if latest is None:
            raise CheckpointError(f"{checkpoint_dir(path)}: no checkpoint (step_*.pt) in run directory {path}")
        return latest
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint file does not exist")
    return path


def torch_archive_problem(path: Path) -> str | None:
    """Why ``path`` is not a ``torch.save`` archive, in words, or None: torch.save writes a
    zip archive holding ``<name>/data.pkl`` (and the tensors' data) under one folder."""
    if not zipfile.is_zipfile(path):  # anything else is foreign or torn
        return "not a zip archive, as torch.save writes, or one cut short"
    try:
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
    except (zipfile.BadZipFile, OSError, ValueError) as err:
        return f"an unreadable zip archive ({err})"
    folders = {name.split("/", 1)[0] for name in names}
    if len(folders) != 1 or not any(name.endswith("/data.pkl") and name.count("/") == 1 for name in names):
        shown = ", ".join(names[:3]) + (" ..." if len(names) > 3 else "")
        return f"a zip archive, but not one torch.save wrote (no <name>/data.pkl; it holds {shown or 'nothing'})"
    return None


def read_checkpoint_file(path: Path, map_location="cpu") -> dict:
    """``torch.load`` (tensors and plain data only) with a :class:`CheckpointError` naming
    the file when the bytes cannot be read (:func:`torch_archive_problem`)."""
    problem = torch_archive_problem(path)
    if problem:
        raise CheckpointError(f"{path}: not a checkpoint file: {problem}")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # noqa: BLE001 - unpickling foreign or torn bytes can raise almost any error type
        # torch's own text goes on with advice on weights_only that does not apply here
        reason = str(err).strip().split(". ")[0]
        raise CheckpointError(f"{path}: cannot read checkpoint ({type(err).__name__}: {reason})") from err


def read_run_checkpoint(
    path_or_run_dir, *, fmt: str, version: int, required, what: str, hints: dict | None = None, map_location="cpu"
) -> dict:
    """Read a checkpoint (a file, or the latest one of a run directory) and check its
    ``format``, ``version`` and ``required`` keys; the dict gets ``'path'`` (str) added.

    Args:
        fmt, version: what the ``format`` and ``version`` fields must hold.
        what: the kind named in errors (e.g. ``"checkpoint"``, ``"baseline checkpoint"``).
        hints: other ``format`` values -> a hint appended to the error (which command
            reads that kind).
    Raises:
        CheckpointError: naming the file (and the field) when it is missing,
            unreadable, of another format or version, or lacks a key.
    """
    path = resolve_checkpoint(path_or_run_dir)
    state = read_checkpoint_file(path, map_location)
    if not isinstance(state, dict) or state.get("format") != fmt:
        hint = (hints or {}).get(state.get("format")) if isinstance(state, dict) else None
        raise CheckpointError(
            f"{path}: not a nemopose {what} (field 'format' is not {fmt!r}){f' ({hint})' if hint else ''}"
        )
    if state.get("version") != version:
        raise CheckpointError(f"{path}: unsupported {what} version {state.get('version')!r} (field 'version')")
    missing = [k for k in required if k not in state]
    if missing:
        raise CheckpointError(f"{path}: checkpoint lacks field '{missing[0]}'")
    check_tensor_digests(state, path)
    state["path"] = str(path)
    return state


def load_checkpoint(path_or_run_dir, map_location="cpu") -> dict:
    """Read and validate a NeMo checkpoint (see :func:`read_run_checkpoint`)."""
    return read_run_checkpoint(
        path_or_run_dir,
        fmt=CHECKPOINT_FORMAT,
        version=CHECKPOINT_VERSION,
        required=_REQUIRED,
        what="checkpoint",
        hints={
            "nemopose-baseline-checkpoint": "it is a baseline checkpoint, which the nemopose baseline commands read"
        },
        map_location=map_location,
    )


@dataclass
class TrainedNeMo:
    """A trained NeMo model of one category, ready for render-and-compare.

    Attributes:
        extractor: the :class:`~nemopose.model.FeatureExtractor`, in eval mode. One
            built by hand may hold any module that maps (B, 3, H, W) RGB in [0, 1] to
            (B, D, H / 8, W / 8) unit features, D the banks' feature size; ``evaluate``,
            ``infer`` and ``estimate_poses`` take it as it is.
        mesh_model: the :class:`~nemopose.model.NeuralMeshModel` (vertex banks per
            subtype + clutter bank), in eval mode.
        meshes: one :class:`~nemopose.mesh.Mesh` per subtype, in subtype (bank) order:
            index ``cad_index - 1`` for ``cad`` / ``multi_cuboid``; a single mesh for
            ``single_cuboid``. Vertex ``v`` of ``meshes[s]`` has bank row
            ``mesh_model.vertex_bank(s)[v]``.
        mesh_type: ``'multi_cuboid'``, ``'single_cuboid'`` or ``'cad'``.
        category: the category name.
        crop_size: ``(H, W)`` of the training crops (inference uses the same crops).
        camera: ``(focal, viewport)`` of the training images (their median), which
            ``infer`` assumes for plain images; None when the checkpoint's ``camera`` is
            None (training data without records to measure).
        object_size: the training crops' median object size, ``sqrt`` of the box area
            in crop pixels (``infer`` frames a given box to it); None with ``camera``.
        config: the run's :class:`~nemopose.engine.config.TrainConfig`.
        clutter_by_subtype: (S, K, D) a clutter bank per subtype, whose clutter model the
            solver takes for each subtype's mesh (the release's models keep one per
            subtype); None: the one shared clutter bank of ``mesh_model``.
        step: optimiser steps the model was trained for.
        path: the checkpoint file.
    """

    extractor: object
    mesh_model: object
    meshes: list
    mesh_type: str
    category: str
    crop_size: tuple[int, int]
    config: object
    step: int = 0
    path: str = ""
    camera: tuple[float, float] | None = None
    object_size: float | None = None
    clutter_by_subtype: torch.Tensor | None = None


def build_models(state: dict, device="cpu", trust_extractor: bool | str = False):
    """The extractor and banks of a checkpoint state, weights loaded (train mode);
    ``trust_extractor`` as :func:`load_for_inference` takes it."""
    from ..model import NeuralMeshModel
    from .config import config_from_json

    path = state.get("path", "<checkpoint>")
    config = config_from_json(state["config"], f"{path} (field 'config')")
    check_extractor_trusted(config.extractor, trust_extractor, path)
    extractor = config.build_extractor(pretrained="none", progress=False)
    bank = NeuralMeshModel(**state["bank_args"])
    try:
        extractor.load_state_dict(state["extractor"])
        bank.load_state_dict(state["banks"])
    except RuntimeError as err:
        raise CheckpointError(
            f"{path}: weights do not fit the model of its config (fields 'extractor'/'banks'): {err}"
        ) from err
    return config, extractor.to(device), bank.to(device)


def check_extractor_trusted(named: str, trust: bool | str, path) -> None:
    """CheckpointError unless the feature extractor of your own that a checkpoint names
    (``named``, its ``config.extractor``; empty: none) is trusted: importing it runs its
    code, which a checkpoint from someone else must not be able to make nemopose do.
    ``trust``: True, or the same ``'package.module:function'`` (``--extractor``)."""
    if isinstance(trust, str) and trust and trust != named:
        said = f"names the extractor {named!r}" if named else "names no extractor of its own"
        raise CheckpointError(f"{path}: field 'config.extractor' {said}, not {trust!r} (--extractor)")
    if named and trust is not True and trust != named:
        raise CheckpointError(
            f"{path}: field 'config.extractor' names a feature extractor of your own, {named!r}; loading the "
            f"checkpoint would import that module and run its code, so nemopose does it only when told to: give "
            f"--extractor {named} (in Python: trust_extractor=True) if you trust the file and the module"
        )


#: A bank row whose norm is further from 1 is not a unit feature (rows of exactly 0 are the
#: zero features an extractor may give at masked cells).
UNIT_TOLERANCE = 1e-3


def check_model_tensors(state: dict, path) -> None:
    """CheckpointError naming the tensor: a non-finite weight (``extractor``), bank row
    (``banks``, ``clutter_by_subtype``) or mesh vertex, or a bank whose rows are not unit
    vectors (each subtype's vertex rows, the clutter rows; see :data:`UNIT_TOLERANCE`)."""
    named = [(f"extractor.{k}", v) for k, v in state["extractor"].items()]
    named += [(f"banks.{k}", v) for k, v in state["banks"].items()]
    meshes = [(k, m) for k, m in enumerate(state["meshes"]) if isinstance(m, dict)]
    named += [(f"meshes[{k}].vertices", m.get("vertices")) for k, m in meshes]
    named.append(("clutter_by_subtype", state.get("clutter_by_subtype")))
    for name, value in named:
        if isinstance(value, torch.Tensor) and value.is_floating_point() and not bool(torch.isfinite(value).all()):
            bad = int((~torch.isfinite(value)).sum())
            raise CheckpointError(f"{path}: tensor '{name}' holds {bad} non-finite values (NaN, inf): a corrupt model")
    banks = state["banks"]
    vertex, counts = banks.get("vertex_features"), banks.get("num_vertices")
    if isinstance(vertex, torch.Tensor) and isinstance(counts, torch.Tensor) and vertex.dim() == 3:
        for s, n in enumerate(counts.tolist()[: vertex.shape[0]]):
            _check_unit_rows(vertex[s, : int(n)], f"banks.vertex_features[{s}]", path)
    if isinstance(banks.get("clutter_features"), torch.Tensor):
        _check_unit_rows(banks["clutter_features"], "banks.clutter_features", path)
    rows = state.get("clutter_by_subtype")
    if isinstance(rows, torch.Tensor) and rows.dim() == 3:
        for s in range(rows.shape[0]):
            _check_unit_rows(rows[s], f"clutter_by_subtype[{s}]", path)


def _check_unit_rows(rows: torch.Tensor, name: str, path) -> None:
    """CheckpointError unless the (N, D) bank ``rows`` are unit vectors (or exactly zero, but not all)."""
    norms = rows.detach().double().norm(dim=-1)
    off = ((norms - 1).abs() > UNIT_TOLERANCE) & (norms != 0)
    if bool(off.any()) or (norms.numel() and not bool((norms != 0).any())):
        row = int(off.nonzero()[0, 0]) if bool(off.any()) else 0
        raise CheckpointError(
            f"{path}: tensor '{name}' row {row} has norm {float(norms[row]):.6g}; feature bank rows are unit vectors "
            "(a corrupt model)"
        )


def load_for_inference(path_or_run_dir, device="cpu", *, trust_extractor: bool | str = False) -> TrainedNeMo:
    """Load a checkpoint (a file, or a run directory's latest) for inference.

    Nothing else is needed: the meshes, banks, weights and settings are all inside.
    ``trust_extractor``: a checkpoint of a feature extractor of your own (its
    ``config.extractor``, ``'package.module:function'``) is loaded only with True or that
    same string, since building it imports that module (:func:`check_extractor_trusted`).
    Raises :class:`CheckpointError` naming the file (and field) when it is missing,
    malformed, corrupt (:func:`check_model_tensors`) or names an untrusted extractor, and
    :class:`~nemopose.engine.config.ConfigError` when a trusted ``extractor`` cannot be
    imported here.
    """
    from ..mesh import Mesh

    state = load_checkpoint(path_or_run_dir, map_location="cpu")
    path = state["path"]
    for key in ("extractor", "banks"):
        if not isinstance(state[key], dict):
            raise CheckpointError(f"{path}: field '{key}' must be a state dict; got {type(state[key]).__name__}")
    if not isinstance(state["meshes"], list):
        raise CheckpointError(f"{path}: malformed field 'meshes' (expected a list)")
    check_model_tensors(state, path)
    config, extractor, bank = build_models(state, device, trust_extractor)
    try:
        meshes = [Mesh(m["vertices"], m["faces"]) for m in state["meshes"]]
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"{path}: malformed field 'meshes' ({err})") from err
    if len(meshes) != bank.num_subtypes or any(m.num_vertices != int(n) for m, n in zip(meshes, bank.num_vertices)):
        raise CheckpointError(f"{path}: field 'meshes' does not match the vertex banks")
    if name_problem(state["category"]):  # a folder name of every output (evaluate's predictions/<category>)
        raise CheckpointError(f"{path}: field 'category': {name_problem(state['category'])}")
    h, w = (int(v) for v in state["crop_size"])
    camera, object_size = _training_camera(state, path)
    return TrainedNeMo(
        extractor=extractor.eval(),
        mesh_model=bank.eval(),
        meshes=[m.to(device) for m in meshes],
        mesh_type=str(state["mesh_type"]),
        category=str(state["category"]),
        crop_size=(h, w),
        config=config,
        step=int(state["step"]),
        path=path,
        camera=camera,
        object_size=object_size,
        clutter_by_subtype=_clutter_by_subtype(state, path, bank, device),
    )


def _training_camera(state: dict, path: str) -> tuple:
    """``((focal, viewport), object_size)`` of the checkpoint's ``camera`` field, or
    ``(None, None)`` where the training data had no records; CheckpointError naming the field."""
    camera = state["camera"]
    if camera is None:
        return None, None
    try:
        focal_viewport = (float(camera["focal"]), float(camera["viewport"]))
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(
            f"{path}: malformed field 'camera' ({err!r}); expected {{'focal': f, 'viewport': v}}"
        ) from err
    if not (focal_viewport[0] > 0 and focal_viewport[1] > 0):
        raise CheckpointError(f"{path}: field 'camera' must hold positive focal and viewport; got {focal_viewport}")
    object_size = camera.get("object_size")
    if not isinstance(object_size, (int, float)) or not object_size > 0 or not math.isfinite(object_size):
        raise CheckpointError(f"{path}: field 'camera.object_size' must be a positive number; got {object_size!r}")
    return focal_viewport, float(object_size)


def _clutter_by_subtype(state: dict, path: str, bank, device):
    """The optional ``clutter_by_subtype`` field, (S, K, D): a clutter bank per subtype (the
    release's models keep one per subtype, ``nemopose import release``), or None."""
    rows = state.get("clutter_by_subtype")
    if rows is None:
        return None
    shape = (bank.num_subtypes, None, bank.feature_dim)
    if not isinstance(rows, torch.Tensor) or rows.dim() != 3 or rows.shape[0] != shape[0] or rows.shape[2] != shape[2]:
        got = tuple(rows.shape) if isinstance(rows, torch.Tensor) else type(rows).__name__
        raise CheckpointError(f"{path}: field 'clutter_by_subtype' must be ({shape[0]}, K, {shape[2]}); got {got}")
    return rows.to(device, torch.float32)
