"""Atomic file writes, shared by every layer (meshes, datasets, checkpoints, results).

A file is written to a temporary file in its own folder and renamed over its path, so a
reader (or a resumed run) sees either the old file or the whole new one, never half of
one. The temporary file is given mode ``0o666`` less the umask, what ``open`` gives a new
file: ``tempfile.mkstemp`` makes it ``0o600``, which would leave datasets, checkpoints and
results unreadable to the rest of a group on a shared machine. (A replaced file does not
keep its old mode, and a folder's default ACL is not consulted.)
"""

from __future__ import annotations

import contextlib
import logging
import os
import tempfile
from pathlib import Path

__all__ = ["atomic_file", "current_umask"]

log = logging.getLogger(__name__)


def _umask_at_import() -> int:
    # Reading the umask means setting it for a moment (another thread creating a file
    # then would get 0o022): done once, at import, for systems without /proc/self/status.
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_UMASK_AT_IMPORT = _umask_at_import()


def current_umask() -> int:
    """The process's file-creation mask: read from ``/proc/self/status`` where Linux
    has it (so a later ``os.umask`` counts), else the mask when this module was imported."""
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    return _UMASK_AT_IMPORT


@contextlib.contextmanager
def atomic_file(path, mode: str = "wb", *, fsync: bool = False):
    """Open a temporary file beside ``path`` (its folder is created when missing); when
    the ``with`` block ends without an error, rename it over ``path`` (after an fsync,
    with ``fsync``). On any error, Ctrl-C included, the temporary file is removed and
    ``path`` is left as it was; an OSError that names no file (a full disk while
    writing) is raised again naming ``path``.

    Args:
        mode: "wb" or "w" (text, UTF-8).
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"mode must be 'wb' or 'w'; got {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode, **({"encoding": "utf-8"} if mode == "w" else {})) as handle:
            try:  # best effort: some file systems refuse it, and Windows has no fchmod
                os.fchmod(handle.fileno(), 0o666 & ~current_umask())
            except (OSError, AttributeError) as err:
                log.debug("%s keeps mkstemp's permissions (%s)", path, err)
            yield handle
            handle.flush()
            if fsync:
                os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(err, OSError) and err.filename is None and err.errno is not None:
            raise OSError(err.errno, err.strerror or str(err), str(path)) from err
        raise
