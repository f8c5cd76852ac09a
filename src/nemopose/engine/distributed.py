"""All rank logic of nemopose: process-group setup, collectives, the DDP wrapper, sync BN.

Launch several processes with ``torchrun`` (env:// rendezvous)::

    torchrun --nproc_per_node 8 -m nemopose train --data DIR --category car --out RUN
    torchrun --nnodes 2 --node_rank 0 --master_addr HOST --master_port 29500 \\
        --nproc_per_node 8 -m nemopose train ...

:func:`init_distributed` reads ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK`` (set by torchrun)
and joins the group with NCCL on CUDA and gloo on CPU. Without those variables (a
plain ``nemopose train``) everything here is a no-op on one process: collectives return
their input, :func:`wrap_ddp` returns the module unchanged.

Collectives and barriers time out after ``NEMOPOSE_DIST_TIMEOUT`` minutes (default 60,
against torch's 10 for NCCL): the other ranks wait in a barrier while rank 0 alone
writes the vertex cache of a large split or fetches ImageNet weights.

What rank 0 alone does (the run-folder lock, evaluate's checks, the vertex cache)
runs through :func:`on_main` or :func:`main_first`, which tell the other ranks when it
failed: they raise :class:`PeerFailed` at once instead of waiting for rank 0 in the
next collective until the timeout (torchrun stops them anyway; ``srun`` and other
launchers do not).

Under several processes the BatchNorm layers can be synchronised
(:func:`convert_batchnorm`, mode ``'sync'``): the statistics of every BN layer are
computed over the whole batch of all processes, so a step equals the single-process
step on the same global batch. CUDA uses ``torch.nn.SyncBatchNorm``; on CPU, where torch
has none, :class:`GlobalBatchNorm2d` does the same with ``all_reduce`` (any backend).
"""

from __future__ import annotations

import contextlib
import inspect
import math
import os
from dataclasses import dataclass
from datetime import timedelta

import torch
import torch.distributed as dist
from torch import nn

from .config import ConfigError

__all__ = [
    "DistContext",
    "resolve_device",
    "init_distributed",
    "shutdown_distributed",
    "is_distributed",
    "world_size",
    "rank",
    "is_main_process",
    "barrier",
    "all_reduce_sum",
    "all_gather_tensors",
    "all_gather_cat",
    "broadcast_object",
    "broadcast_module",
    "PeerFailed",
    "on_main",
    "main_first",
    "on_every_rank",
    "wrap_ddp",
    "unwrap",
    "no_sync",
    "convert_batchnorm",
    "GlobalBatchNorm2d",
]


@dataclass(frozen=True)
class DistContext:
    """Where this process stands: ``rank`` of ``world_size``, ``local_rank`` on its node,
    its ``device``, the ``backend`` (None on one process), and whether
    :func:`init_distributed` created the process group (``owns_group``)."""

    rank: int
    world_size: int
    local_rank: int
    device: torch.device
    backend: str | None
    owns_group: bool = False

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """``'auto'`` -> ``cuda:<local_rank>`` when CUDA is available, else ``cpu``;
    ``'cuda'`` raises :class:`ConfigError` (a ValueError) when CUDA is not available."""
    if name not in ("auto", "cpu", "cuda"):
        raise ConfigError(f"device must be auto, cpu or cuda; got {name!r}")
    if name == "cpu" or (name == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise ConfigError("device 'cuda' was requested but CUDA is not available (use --device cpu or auto)")
    return torch.device("cuda", local_rank % max(1, torch.cuda.device_count()))


def _env_int(name: str, default: int) -> int:
    value = os.environ.get(name)
    if value is None or value == "":
        return default
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"environment variable {name} must be an integer; got {value!r}") from None


DIST_TIMEOUT_ENV = "NEMOPOSE_DIST_TIMEOUT"
DEFAULT_DIST_TIMEOUT_MIN = 60.0


def dist_timeout() -> timedelta:
    """How long a collective may wait: ``NEMOPOSE_DIST_TIMEOUT`` minutes, default 60."""
    value = os.environ.get(DIST_TIMEOUT_ENV, "")
    if value == "":
        return timedelta(minutes=DEFAULT_DIST_TIMEOUT_MIN)
    try:
        minutes = float(value)
    except ValueError:
        minutes = math.nan
    if not (math.isfinite(minutes) and minutes > 0):
        raise ConfigError(
            f"environment variable {DIST_TIMEOUT_ENV} must be a positive number of minutes; got {value!r}"
        )
    return timedelta(minutes=minutes)


def init_distributed(device: str = "auto") -> DistContext:
    """Join the process group described by torchrun's environment (env://), if any.

    ``WORLD_SIZE`` unset or 1: a single process, no group. Otherwise the backend is
    NCCL on CUDA and gloo on CPU, the CUDA device is ``cuda:LOCAL_RANK`` (``cuda:0``
    where each process sees one GPU of its own, as with ``srun --gpus-per-task 1``) and
    the timeout is :func:`dist_timeout`. When a group already exists (created by the
    caller) it is used as it is, and the process's current CUDA device is set.
    """
    world = _env_int("WORLD_SIZE", 1)
    local_rank = _env_int("LOCAL_RANK", 0)
    dev = resolve_device(device, local_rank)
    if dist.is_available() and dist.is_initialized():
        if dev.type == "cuda":
            torch.cuda.set_device(dev)  # object collectives (broadcast_object) use the current device
        return DistContext(
            dist.get_rank(), dist.get_world_size(), local_rank, dev, dist.get_backend(), owns_group=False
        )
    if world <= 1:
        return DistContext(0, 1, 0, dev, None)
    if not dist.is_available():  # pragma: no cover - torch builds without distributed
        raise RuntimeError("WORLD_SIZE > 1 but this torch build has no torch.distributed")
    rank_ = _env_int("RANK", 0)
    timeout = dist_timeout()
    backend = "nccl" if dev.type == "cuda" else "gloo"
    # torchrun sets LOCAL_WORLD_SIZE: its processes share the node's GPUs. Other launchers
    # may give each process one GPU of its own (then it is cuda:0 whatever LOCAL_RANK).
    shared_gpus = "LOCAL_WORLD_SIZE" in os.environ or torch.cuda.device_count() > 1
    if dev.type == "cuda" and shared_gpus and local_rank >= torch.cuda.device_count():
        # resolve_device would wrap round, and NCCL refuses two processes on one GPU
        raise ConfigError(
            f"LOCAL_RANK is {local_rank} but {torch.cuda.device_count()} CUDA devices are visible: NCCL needs one GPU "
            f"per process (torchrun --nproc_per_node {torch.cuda.device_count()} or fewer)"
        )
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    kwargs = {"device_id": dev} if dev.type == "cuda" else {}
    dist.init_process_group(
        backend=backend, init_method="env://", rank=rank_, world_size=world, timeout=timeout, **kwargs
    )
    return DistContext(rank_, world, local_rank, dev, backend, owns_group=True)


def shutdown_distributed(ctx: DistContext) -> None:
    """Destroy the process group if :func:`init_distributed` created it."""
    if ctx.owns_group and dist.is_initialized():
        dist.destroy_process_group()


def is_distributed() -> bool:
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def world_size() -> int:
    return dist.get_world_size() if is_distributed() else 1


def rank() -> int:
    return dist.get_rank() if is_distributed() else 0


def is_main_process() -> bool:
    """True on rank 0 (and on a single process): the one that writes files and logs."""
    return rank() == 0


def barrier() -> None:
    if is_distributed():
        dist.barrier()


def all_reduce_sum(tensor: torch.Tensor) -> torch.Tensor:
    """The element-wise sum of ``tensor`` over all processes (a new tensor; the input
    itself on one process)."""
    if not is_distributed():
        return tensor
    out = tensor.clone()
    dist.all_reduce(out, op=dist.ReduceOp.SUM)
    return out


def all_gather_tensors(tensor: torch.Tensor) -> list[torch.Tensor]:
    """Every process's ``tensor``, in rank order; the first dimension may differ.

    Args:
        tensor: (N_r, ...) on this process; the trailing dimensions and the dtype must
            be the same on every process.
    Returns:
        ``[t_0, ..., t_{W-1}]`` with ``t_r`` of shape (N_r, ...); ``[tensor]`` on one process.
    """
    if not is_distributed():
        return [tensor]
    tensor = tensor.contiguous()
    if tensor.dim() == 0:
        tensor = tensor[None]
    n = torch.tensor([tensor.shape[0]], dtype=torch.int64, device=tensor.device)
    sizes = [torch.zeros_like(n) for _ in range(dist.get_world_size())]
    dist.all_gather(sizes, n)
    sizes = [int(s) for s in sizes]
    # Pad to the largest size (at least one row: some backends dislike empty tensors).
    rows = max(1, max(sizes))
    padded = tensor.new_zeros((rows, *tensor.shape[1:]))
    padded[: tensor.shape[0]] = tensor
    out = [torch.empty_like(padded) for _ in sizes]
    dist.all_gather(out, padded)
    return [t[:s] for t, s in zip(out, sizes)]


def all_gather_cat(tensor: torch.Tensor) -> torch.Tensor:
    """:func:`all_gather_tensors` concatenated along dim 0 (rank 0's rows first)."""
    parts = all_gather_tensors(tensor)
    return parts[0] if len(parts) == 1 else torch.cat(parts, dim=0)


def broadcast_object(obj, src: int = 0):
    """``obj`` of rank ``src`` on every process (picklable objects)."""
    if not is_distributed():
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=src)
    return box[0]


def broadcast_module(module: nn.Module, src: int = 0) -> nn.Module:
    """Copy rank ``src``'s parameters and buffers into ``module`` on every process (in
    place; what DDP does at construction, for a module that no DDP wrapper holds)."""
    if is_distributed():
        with torch.no_grad():
            for tensor in module.state_dict(keep_vars=True).values():
                dist.broadcast(tensor.data, src=src)
    return module


class PeerFailed(RuntimeError):
    """Raised on the other ranks when one rank failed in :func:`on_main`,
    :func:`main_first` or :func:`on_every_rank`; the failing rank raises the error
    itself (the command line prints only that one)."""


def _share_main_outcome(fn):
    """Rank 0: ``fn()``, then tell every rank whether it raised. Other ranks: None,
    or :class:`PeerFailed` naming rank 0's error."""
    if rank() == 0:
        try:
            result = fn()
        except BaseException as err:
            broadcast_object(f"{type(err).__name__}: {err}")
            raise
        broadcast_object(None)
        return result
    failure = broadcast_object(None)
    if failure is not None:
        raise PeerFailed(f"rank 0 failed: {failure}")
    return None


def on_main(fn):
    """``fn()`` on rank 0 only (its result there, None elsewhere); when it raises, every
    other rank raises :class:`PeerFailed`. On one process: ``fn()``."""
    if not is_distributed():
        return fn()
    return _share_main_outcome(fn)


def main_first(fn):
    """``fn()`` on rank 0, then on the other ranks: for work rank 0 must do first, such
    as filling a cache that the others then read. When rank 0's call raises, the others
    raise :class:`PeerFailed` instead of calling ``fn``; when another rank's call
    raises, every rank stops (:func:`on_every_rank`). On one process: ``fn()``."""
    if not is_distributed():
        return fn()
    result = _share_main_outcome(fn)
    return on_every_rank(lambda: result if rank() == 0 else fn())


def on_every_rank(fn):
    """``fn()`` on every rank, which must call no collective itself; when it raises on
    any rank, every rank raises: its own error, or :class:`PeerFailed` naming the first
    rank that failed. For checks whose outcome may differ between ranks (what each
    node's file system shows). On one process: ``fn()``."""
    if not is_distributed():
        return fn()
    result, own, failure = None, None, None
    try:
        result = fn()
    except BaseException as err:  # Ctrl-C too: the other ranks must not wait for this one
        own, failure = err, f"{type(err).__name__}: {err}"
    failures = [None] * world_size()
    dist.all_gather_object(failures, failure)
    if own is not None:
        raise own
    for r, message in enumerate(failures):
        if message is not None:
            raise PeerFailed(f"rank {r} failed: {message}")
    return result


def wrap_ddp(module: nn.Module, ctx: DistContext, broadcast_buffers: bool = True) -> nn.Module:
    """``DistributedDataParallel(module)`` under several processes, else ``module``.

    DDP averages gradients over the processes (the caller scales its loss accordingly)
    and copies rank 0's parameters to every process at construction.
    """
    if ctx.world_size <= 1:
        return module
    from torch.nn.parallel import DistributedDataParallel

    device_ids = [ctx.device.index] if ctx.device.type == "cuda" else None
    # newer torch renames broadcast_buffers (with a FutureWarning on every rank); the new
    # name also copies rank 0's buffers once at construction, where all ranks agree anyway
    if "forward_sync_buffers" in inspect.signature(DistributedDataParallel).parameters:
        buffers = {"forward_sync_buffers": broadcast_buffers}
    else:
        buffers = {"broadcast_buffers": broadcast_buffers}
    return DistributedDataParallel(module, device_ids=device_ids, **buffers)


def unwrap(module: nn.Module) -> nn.Module:
    """The module inside a DDP wrapper (or the module itself)."""
    from torch.nn.parallel import DistributedDataParallel

    return module.module if isinstance(module, DistributedDataParallel) else module


def no_sync(module: nn.Module):
    """DDP's ``no_sync()`` (skip the gradient all-reduce of this backward) or a no-op."""
    from torch.nn.parallel import DistributedDataParallel

    return module.no_sync() if isinstance(module, DistributedDataParallel) else contextlib.nullcontext()


# -- synchronised BatchNorm -------------------------------------------------------------------


class _GlobalBatchNormFn(torch.autograd.Function):
    """Training-mode batch norm with statistics over all processes (sum all-reduces).

    ``y = (x - mean) / sqrt(var + eps) * weight + bias`` with ``mean``/``var`` (biased)
    over the batch and spatial positions of all processes; the backward all-reduces the
    two per-channel gradient sums, so ``grad x`` is the gradient of the sum of every
    process's loss.
    """

    @staticmethod
    def forward(ctx, x, weight, bias, eps):
        dims = [0] + list(range(2, x.dim()))
        count_local = x.numel() // x.shape[1]
        stats = torch.cat([x.sum(dims), x.new_tensor([float(count_local)])])
        stats = all_reduce_sum(stats)
        count = stats[-1]
        mean = stats[:-1] / count
        shape = (1, -1) + (1,) * (x.dim() - 2)
        xm = x - mean.view(shape)
        var = all_reduce_sum((xm * xm).sum(dims)) / count
        invstd = torch.rsqrt(var + eps)
        xhat = xm * invstd.view(shape)
        ctx.save_for_backward(xhat, invstd, weight, count)
        ctx.dims = dims
        ctx.mark_non_differentiable(mean, var, count)
        return xhat * weight.view(shape) + bias.view(shape), mean, var, count

    @staticmethod
    def backward(ctx, grad_y, _grad_mean, _grad_var, _grad_count):
        xhat, invstd, weight, count = ctx.saved_tensors
        dims = ctx.dims
        shape = (1, -1) + (1,) * (xhat.dim() - 2)
        grad_bias = grad_y.sum(dims)
        grad_weight = (grad_y * xhat).sum(dims)
        sums = all_reduce_sum(torch.cat([grad_bias, grad_weight]))
        c = grad_bias.shape[0]
        mean_gb, mean_gw = sums[:c] / count, sums[c:] / count
        grad_x = (weight * invstd).view(shape) * (grad_y - mean_gb.view(shape) - xhat * mean_gw.view(shape))
        # Parameter gradients are this process's share; DDP all-reduces them.
        return grad_x, grad_weight, grad_bias, None


class GlobalBatchNorm2d(nn.BatchNorm2d):
    """``BatchNorm2d`` whose training statistics span all processes (works with gloo).

    Same parameters and buffers as ``nn.BatchNorm2d`` (checkpoints are interchangeable).
    Evaluation mode, or a single process, behaves exactly like ``BatchNorm2d``. Running
    statistics use the global mean and the unbiased global variance, as a single
    process would on the whole batch. Requires affine parameters and running stats.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (self.training and is_distributed()):
            return super().forward(x)
        if x.dim() != 4:
            raise ValueError(f"expected input of shape (B, C, H, W); got {tuple(x.shape)}")
        y, mean, var, count = _GlobalBatchNormFn.apply(x, self.weight, self.bias, self.eps)
        with torch.no_grad():
            self.num_batches_tracked.add_(1)
            m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
            unbiased = var * (count / (count - 1).clamp(min=1))
            self.running_mean.mul_(1 - m).add_(mean.detach(), alpha=m)
            self.running_var.mul_(1 - m).add_(unbiased.detach(), alpha=m)
        return y

    @classmethod
    def convert(cls, module: nn.Module) -> nn.Module:
        """Replace every ``BatchNorm2d`` in ``module`` (recursively) by this class,
        keeping its parameters and buffers."""
        if isinstance(module, nn.BatchNorm2d) and not isinstance(module, cls):
            if not (module.affine and module.track_running_stats):
                raise ValueError("GlobalBatchNorm2d needs affine=True and track_running_stats=True")
            new = cls(
                module.num_features, module.eps, module.momentum, device=module.weight.device, dtype=module.weight.dtype
            )
            new.load_state_dict(module.state_dict())
            new.train(module.training)
            return new
        for name, child in module.named_children():
            module._modules[name] = cls.convert(child)
        return module


def convert_batchnorm(module: nn.Module, mode: str, ctx: DistContext) -> nn.Module:
    """Prepare the BatchNorm layers of ``module`` for ``mode`` (see ``TrainConfig.batch_norm``).

    ``'sync'`` under several processes: ``torch.nn.SyncBatchNorm`` on CUDA,
    :class:`GlobalBatchNorm2d` elsewhere. ``'local'`` and ``'frozen'`` (and any mode on
    one process) leave the layers as they are; freezing happens in the train loop.
    """
    if mode not in ("sync", "local", "frozen"):
        raise ValueError(f"batch_norm must be sync, local or frozen; got {mode!r}")
    if mode != "sync" or ctx.world_size <= 1:
        return module
    if ctx.device.type == "cuda":
        return nn.SyncBatchNorm.convert_sync_batchnorm(module)
    return GlobalBatchNorm2d.convert(module)
