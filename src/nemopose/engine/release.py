"""``nemopose import release``: the published release's trained models as nemopose runs.

The release (the code behind the paper's tables) offers one checkpoint per PASCAL3D+ class,
``saved_model_<category>_799.pth`` in ``NeMo_Single_799.zip`` / ``NeMo_Multi_799.zip``.
What such a file holds (``docs/release-models.md``):

* ``state``: the network's state dict, saved from ``torch.nn.DataParallel`` (every key
  starts with ``module.``), for :class:`~nemopose.model.release.ReleaseFeatureExtractor`;
* ``memory``: one (rows, 128) tensor per feature bank (one per subtype for MultiCuboid:
  entry ``k - 1`` for mesh ``k.off``; one for SingleCuboid). Rows ``[0, n)`` are the
  vertex features of that subtype's mesh, in the vertex order of the release's cuboid
  files (``n`` its vertex count); rows ``[n, n + 5 * 512)`` its clutter bank;
* ``args``: an ``argparse.Namespace`` of the training flags; ``timestamp``: an int.

:func:`import_release` checks all of it against the meshes the banks belong to and
writes a run folder that every nemopose command reads (``config.json``,
``checkpoints/step_00000000.pt``, ``provenance.json``: the source file, its sha256, the
release's training flags, the meshes). Files from others are loaded with
``torch.load(weights_only=True)``, which admits tensors and plain data, and the one
class the format needs, ``argparse.Namespace``, as data; anything else is refused, and
so is every malformed field, naming the file and the key.
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import torch

from ..locks import FolderLock
from .checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    CheckpointError,
    checkpoint_path,
    save_checkpoint,
    torch_archive_problem,
)

__all__ = [
    "ReleaseCheckpoint",
    "read_release_checkpoint",
    "import_release",
    "RELEASE_MESH_TYPES",
    "release_object_size",
]

#: ``--mesh`` choices: the release's two archives.
RELEASE_MESH_TYPES = ("single_cuboid", "multi_cuboid")
_PREFIX = "module."
_UNIT_TOLERANCE = 1e-3  # a bank row whose norm is further from 1 is not a unit feature


@dataclass(frozen=True)
class ReleaseCheckpoint:
    """A release checkpoint, read and checked (:func:`read_release_checkpoint`).

    Attributes:
        path: the file; sha256: its hex digest.
        extractor_state: the network's state dict without the ``module.`` prefix.
        memory: the banks, one (rows, D) float32 tensor per subtype.
        args: the training flags (``vars`` of its ``argparse.Namespace``), JSON values.
        timestamp: its ``timestamp`` (None when absent).
    """

    path: Path
    sha256: str
    extractor_state: dict
    memory: list
    args: dict
    timestamp: int | None


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _load_safely(path: Path) -> object:
    """``torch.load(weights_only=True)`` admitting ``argparse.Namespace`` (as data) and nothing else."""
    problem = torch_archive_problem(path)
    if problem:
        raise CheckpointError(f"{path}: not a torch checkpoint: {problem}")
    try:
        with torch.serialization.safe_globals([argparse.Namespace]):
            return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - unpickling foreign bytes raises many error types
        text = str(err)
        found = re.search(r"[Uu]nsupported (?:global: )?GLOBAL ([\w.]+)", text)
        if found:
            raise CheckpointError(
                f"{path}: holds a pickled object of type {found.group(1)}, which a release checkpoint does not (it "
                "holds tensors, plain data and an argparse.Namespace); nemopose does not unpickle it, as it could "
                "run code"
            ) from None
        raise CheckpointError(
            f"{path}: cannot read it as a torch checkpoint ({type(err).__name__}: {text.split('. ')[0]})"
        ) from None


def _json_value(value):
    """The release's flag values as JSON (other objects as their ``repr``)."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value if not isinstance(value, float) or math.isfinite(value) else repr(value)
    if isinstance(value, (list, tuple)):
        return [_json_value(v) for v in value]
    return repr(value)


def read_release_checkpoint(path) -> ReleaseCheckpoint:
    """Read a release checkpoint safely and check its layout against the release's network.

    Raises:
        CheckpointError: naming the file and the key: not a torch archive, a pickled
            object other than ``argparse.Namespace``, a missing or unexpected key, a
            tensor of the wrong shape, a key without the ``module.`` prefix, a malformed
            or non-unit ``memory`` bank, non-finite values.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: release checkpoint file does not exist")
    raw = _load_safely(path)
    if not isinstance(raw, dict):
        raise CheckpointError(f"{path}: expected a dict with keys 'state', 'memory', 'args'; got {type(raw).__name__}")
    for key in ("state", "memory", "args"):
        if key not in raw:
            raise CheckpointError(
                f"{path}: key {key!r} missing (a release checkpoint holds 'state', 'memory', 'args', 'timestamp')"
            )
    if not isinstance(raw["args"], argparse.Namespace):
        raise CheckpointError(
            f"{path}: key 'args': expected the training flags (argparse.Namespace); got {type(raw['args']).__name__}"
        )
    expected = _release_layout()
    state = _strip_prefix(path, raw["state"])
    _check_state(path, state, expected)
    feature_dim = expected["out_layer.weight"].shape[0]
    memory = _check_memory(path, raw["memory"], feature_dim)
    timestamp = raw.get("timestamp")
    return ReleaseCheckpoint(
        path=path,
        sha256=_sha256(path),
        extractor_state=state,
        memory=memory,
        args={k: _json_value(v) for k, v in sorted(vars(raw["args"]).items())},
        timestamp=int(timestamp) if isinstance(timestamp, int) and not isinstance(timestamp, bool) else None,
    )


@functools.lru_cache(maxsize=1)
def _release_layout() -> dict:
    """The release network's state dict keys -> tensors of their shapes and dtypes (on the
    meta device: built once per process, without allocating its weights)."""
    from ..model.release import ReleaseFeatureExtractor

    with torch.device("meta"):
        return ReleaseFeatureExtractor(pretrained="none", progress=False).state_dict()


def _strip_prefix(path: Path, state) -> dict:
    if not isinstance(state, dict) or not state:
        raise CheckpointError(f"{path}: key 'state': expected the network's state dict; got {type(state).__name__}")
    out = {}
    for key, value in state.items():
        if not isinstance(key, str) or not key.startswith(_PREFIX):
            raise CheckpointError(
                f"{path}: key 'state.{key}': expected every key to start with {_PREFIX!r} (torch.nn.DataParallel)"
            )
        if not isinstance(value, torch.Tensor):
            raise CheckpointError(f"{path}: key 'state.{key}': expected a tensor; got {type(value).__name__}")
        out[key[len(_PREFIX) :]] = value
    return out


def _check_state(path: Path, state: dict, expected: dict) -> None:
    """Every key of the release network with its shape, and finite weights; a file saved by
    an older torch may lack BatchNorm's ``num_batches_tracked`` counters (unused in eval)."""
    for key, ref in expected.items():
        if key not in state:
            if key.endswith("num_batches_tracked"):
                state[key] = torch.zeros(ref.shape, dtype=ref.dtype)
                continue
            raise CheckpointError(f"{path}: key 'state.{_PREFIX}{key}' missing (the release network's layer {key})")
        if tuple(state[key].shape) != tuple(ref.shape):
            raise CheckpointError(
                f"{path}: key 'state.{_PREFIX}{key}': expected shape {tuple(ref.shape)}; got {tuple(state[key].shape)}"
            )
        if state[key].is_floating_point() and not bool(torch.isfinite(state[key]).all()):
            raise CheckpointError(f"{path}: key 'state.{_PREFIX}{key}' holds non-finite values (a corrupt file)")
    extra = sorted(set(state) - set(expected))
    if extra:
        raise CheckpointError(f"{path}: key 'state.{_PREFIX}{extra[0]}' is not a layer of the release network")


def _check_memory(path: Path, memory, feature_dim: int) -> list:
    if not isinstance(memory, (list, tuple)) or not memory:
        raise CheckpointError(f"{path}: key 'memory': expected a list of feature banks; got {type(memory).__name__}")
    banks = []
    for k, bank in enumerate(memory):
        where = f"{path}: key 'memory[{k}]'"
        if (
            not isinstance(bank, torch.Tensor)
            or bank.dim() != 2
            or bank.shape[1] != feature_dim
            or not bank.is_floating_point()
        ):
            shape = tuple(bank.shape) if isinstance(bank, torch.Tensor) else type(bank).__name__
            raise CheckpointError(f"{where}: expected a (rows, {feature_dim}) float tensor; got {shape}")
        bank = bank.detach().to(torch.float32)
        if not bool(torch.isfinite(bank).all()):
            raise CheckpointError(f"{where}: holds non-finite values (a corrupt file)")
        norms = bank.norm(dim=1)
        off = ((norms - 1).abs() > _UNIT_TOLERANCE).nonzero()
        if off.numel():
            row = int(off[0, 0])
            raise CheckpointError(f"{where}: row {row} has norm {float(norms[row]):.4g}; bank rows are unit features")
        banks.append(bank)
    return banks


def _read_meshes(meshes_dir: Path, mesh_type: str) -> list:
    """The release's cuboid files of one class (``CAD_single/<cat>/01.off`` or
    ``CAD_multi/<cat>/NN.off``), in subtype order."""
    from ..mesh import read_off

    if not meshes_dir.is_dir():
        raise CheckpointError(
            f"{meshes_dir}: expected the release's cuboid folder (CAD_single/<category> or CAD_multi/<category>)"
        )
    files = sorted(p for p in meshes_dir.iterdir() if re.fullmatch(r"\d{2}\.off", p.name, flags=re.ASCII))
    if not files:
        raise CheckpointError(f"{meshes_dir}: no cuboid files named 01.off, 02.off, ...")
    numbers = [int(p.stem) for p in files]
    if numbers != list(range(1, len(files) + 1)):
        raise CheckpointError(
            f"{meshes_dir}: the cuboid files must be numbered 01.off .. {len(files):02d}.off without gaps; found "
            f"{numbers}"
        )
    if mesh_type == "single_cuboid" and len(files) != 1:
        raise CheckpointError(
            f"{meshes_dir}: a SingleCuboid model has one mesh (01.off); found {len(files)} (a CAD_multi folder?)"
        )
    return [(p, read_off(p, dtype=torch.float64)) for p in files]


def release_object_size(meshes, viewport: float = 3000.0, distance: float = 5.0) -> float:
    """The object size (``sqrt`` of the box area, crop pixels) that ``infer --boxes`` frames
    a box to, for a model whose training crops are unknown: the median over the 144
    initial poses (12 azimuths x 4 elevations x 3 thetas) of the projected box of each
    mesh at the crops' reference distance 5, focal 1 (the PASCAL3D+ crop rule)."""
    from ..geometry import PascalCamera
    from ..pose.grid import init_poses

    poses = init_poses(144)  # (P, 3) azimuth, elevation, theta
    P = poses.shape[0]
    full = lambda value: torch.full((P,), float(value), dtype=torch.float64)
    camera = PascalCamera(
        poses[:, 0],
        poses[:, 1],
        poses[:, 2],
        full(distance),
        torch.zeros(P, 2, dtype=torch.float64),
        full(1.0),
        full(viewport),
    )
    sizes = []
    for mesh in meshes:
        points = camera.to_pixels(mesh.vertices.to(torch.float64))[..., :2]  # (P, V, 2)
        extent = points.amax(1) - points.amin(1)  # (P, 2)
        sizes.append(torch.sqrt(extent[:, 0] * extent[:, 1]))
    return float(torch.cat(sizes).median())


def _check_banks_fit_meshes(release: ReleaseCheckpoint, meshes, mesh_type: str, meshes_dir) -> int:
    """The clutter rows per bank (the same for every bank); CheckpointError unless there
    is one bank per mesh and bank ``k``'s vertex rows are mesh ``k``'s vertex count."""
    if len(release.memory) != len(meshes):
        raise CheckpointError(
            f"{release.path}: key 'memory' holds {len(release.memory)} feature banks but {meshes_dir} holds "
            f"{len(meshes)} "
            f"{mesh_type} meshes (one bank per mesh: a {'NeMo_Multi' if len(release.memory) > 1 else 'NeMo_Single'} "
            "checkpoint goes with CAD_multi / CAD_single meshes)"
        )
    expected = release.args.get("num_noise", 5) * release.args.get("max_group", 512)
    if not isinstance(expected, int) or expected < 1:
        raise CheckpointError(
            f"{release.path}: key 'args': num_noise * max_group must be a positive int; got {expected!r}"
        )
    for k, ((mesh_file, mesh), bank) in enumerate(zip(meshes, release.memory)):
        if bank.shape[0] - expected != mesh.num_vertices:
            raise CheckpointError(
                f"{release.path}: key 'memory[{k}]' has {bank.shape[0]} rows, i.e. {bank.shape[0] - expected} vertex "
                f"rows "
                f"before its {expected} clutter rows (num_noise * max_group), but {mesh_file} has {mesh.num_vertices} "
                "vertices: the bank belongs to other meshes (use the release's own cuboid files, or --cad with its "
                "rule)"
            )
    return expected


def _check_identity(release: ReleaseCheckpoint, category: str, mesh_type: str) -> None:
    """The flags' category (``type_``) and mesh kind (``mesh_d``), where they say, must be these."""
    said = release.args.get("type_")
    if isinstance(said, str) and said and said != category:
        raise CheckpointError(f"{release.path}: key 'args.type_' says category {said!r}, not {category!r} (--category)")
    kind = release.args.get("mesh_d")
    if isinstance(kind, str) and kind in ("single", "multi") and f"{kind}_cuboid" != mesh_type:
        raise CheckpointError(f"{release.path}: key 'args.mesh_d' says {kind!r} cuboids, not {mesh_type} (--mesh)")


def import_release(checkpoint, out_dir, *, category: str, mesh_type: str, meshes_dir=None, cad_dir=None) -> Path:
    """Write a nemopose run folder for a release checkpoint (see the module docstring).

    Args:
        checkpoint: ``saved_model_<category>_799.pth``.
        out_dir: the run folder to write (new, or one this function wrote for the same file).
        category: a PASCAL3D+ class (the release's crop size and distance are its).
        mesh_type: ``single_cuboid`` or ``multi_cuboid``.
        meshes_dir: the release's ``CAD_single/<category>`` or ``CAD_multi/<category>``; or
        cad_dir: the class's CAD folder (``CAD/<category>``), from which identical cuboids
            are made by the release's rule into ``out_dir/meshes``.
    Returns:
        The checkpoint file written (``out_dir/checkpoints/step_00000000.pt``).
    Raises:
        CheckpointError: naming the file and key of whatever does not fit.
    """
    from ..data.prepare.pascal3d import PASCAL3D_CROP_SIZES

    if mesh_type not in RELEASE_MESH_TYPES:
        raise CheckpointError(f"mesh_type must be one of {RELEASE_MESH_TYPES}; got {mesh_type!r}")
    if category not in PASCAL3D_CROP_SIZES:
        raise CheckpointError(
            f"category {category!r}: the release's models are of the PASCAL3D+ classes {sorted(PASCAL3D_CROP_SIZES)}"
        )
    if (meshes_dir is None) == (cad_dir is None):
        raise CheckpointError(
            "give the release's cuboid meshes (meshes_dir) or the class's CAD models (cad_dir), one of them"
        )
    release = read_release_checkpoint(checkpoint)
    _check_identity(release, category, mesh_type)
    out_dir = Path(out_dir)
    # one writer per run folder: the lock a training into it takes too
    with FolderLock.acquire(out_dir, what="nemopose import release", error=CheckpointError):
        return _write_run(release, out_dir, category, mesh_type, meshes_dir, cad_dir)


def _write_run(release: ReleaseCheckpoint, out_dir: Path, category: str, mesh_type: str, meshes_dir, cad_dir) -> Path:
    """:func:`import_release`'s run folder, once it is locked."""
    from .. import __version__
    from ..data.format import atomic_write_text
    from ..data.prepare.pascal3d import PASCAL3D_CROP_SIZES
    from ..mesh import make_cuboids
    from ..model import NeuralMeshModel
    from ..model.release import RELEASE_BACKBONE
    from .config import TrainConfig, save_config

    if cad_dir is not None:
        meshes_dir = out_dir / "meshes"
        make_cuboids(cad_dir, meshes_dir, mode=mesh_type.split("_")[0], rule="release")
    meshes = _read_meshes(Path(meshes_dir), mesh_type)
    num_clutter = _check_banks_fit_meshes(release, meshes, mesh_type, meshes_dir)
    feature_dim = release.memory[0].shape[1]

    config = TrainConfig(
        category=category,
        mesh_type=mesh_type,
        backbone=RELEASE_BACKBONE,
        feature_dim=feature_dim,
        num_clutter=num_clutter,
        vertex_mean="batch",
        background_cells="no_vertex",
    )
    counts = [m.num_vertices for _, m in meshes]
    bank = NeuralMeshModel(counts, feature_dim=feature_dim, num_clutter=num_clutter, vertex_mean="batch")
    with torch.no_grad():
        for k, (n, rows) in enumerate(zip(counts, release.memory)):
            bank.vertex_features[k, :n] = rows[:n]
        # the clutter model is each bank's own clutter rows (kept per subtype: the release's inference uses the
        # subtype's); the shared bank holds the first's, which training from this run would continue
        bank.clutter_features.copy_(release.memory[0][counts[0] :])
    state = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "config": config.to_json(),
        "category": category,
        "mesh_type": mesh_type,
        "crop_size": list(PASCAL3D_CROP_SIZES[category]),
        "camera": {"focal": 1.0, "viewport": 3000.0, "object_size": release_object_size([m for _, m in meshes])},
        "meshes": [{"vertices": m.vertices.to(torch.float32), "faces": m.faces} for _, m in meshes],
        "extractor": release.extractor_state,
        "banks": bank.state_dict(),
        "bank_args": dict(num_vertices=counts, feature_dim=feature_dim, num_clutter=num_clutter, vertex_mean="batch"),
        "clutter_by_subtype": torch.stack([rows[n:] for n, rows in zip(counts, release.memory)]),
        "step": 0,
        "epoch": 0,
    }
    state["nemopose_version"] = __version__
    provenance = {
        "source": str(release.path.resolve()),
        "sha256": release.sha256,
        "timestamp": release.timestamp,
        "release_args": release.args,
        "category": category,
        "mesh_type": mesh_type,
        "meshes": {str(p.resolve()): _sha256(p) for p, _ in meshes},
        "meshes_from": "cad_dir (the release's cuboid rule)" if cad_dir is not None else "meshes_dir",
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    save_config(config, out_dir)
    atomic_write_text(out_dir / "provenance.json", json.dumps(provenance, indent=2, sort_keys=True) + "\n")
    return save_checkpoint(checkpoint_path(out_dir, 0), state)
