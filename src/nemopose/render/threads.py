"""How many threads nemopose's CPU kernels use: torch's intra-op count.

One setting for torch and the numba kernels, so that ``torch.set_num_threads`` and
``OMP_NUM_THREADS`` (which ``torchrun`` sets to 1 per process) limit both. Numba's
OpenMP threading layer also resets the process's OpenMP thread count, which is torch's,
to all cores when its pool starts. Left so, a process would extract its first batch's
features with fewer threads than the later ones, which rounds differently, and every
``torchrun`` process would use every core; so the pool is started on import and
torch's count put back.
"""

from __future__ import annotations

import functools

import numba
import torch

__all__ = ["kernel_threads", "with_torch_threads"]

# Start numba's pool now, on import, where torch's count can be put back; any numba
# thread call (even ``numba.get_num_threads``) would start it later, out of sight.
_torch_count = torch.get_num_threads()
numba.get_num_threads()
torch.set_num_threads(_torch_count)


def kernel_threads() -> int:
    """Threads for a CPU kernel: ``torch.get_num_threads()``, at most numba's pool size."""
    return max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS))


def with_torch_threads(fn):
    """Decorator for functions that launch parallel numba kernels: they run on
    :func:`kernel_threads` threads (torch's count at the call)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        numba.set_num_threads(kernel_threads())
        return fn(*args, **kwargs)

    return wrapper
