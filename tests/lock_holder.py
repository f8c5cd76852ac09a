"""Test helper: another process holding a folder's lock (:mod:`nemopose.locks`), as a
running command does, for the tests that a second writer is refused."""

import os
import subprocess
import sys

_HOLDER = """
import sys, time
from nemopose.locks import FolderLock
lock = FolderLock.acquire(sys.argv[1], what="a test holder", shared=sys.argv[2] == "shared", file=sys.argv[3] == "file")
print("locked", flush=True)
time.sleep(120)
"""


def hold_in_another_process(path, shared: bool = False, file: bool = False) -> subprocess.Popen:
    """A process holding the lock of the folder ``path`` (``file``: of the output file
    ``path``) until :func:`stop`; returns once it holds it."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    args = [sys.executable, "-c", _HOLDER, str(path), "shared" if shared else "-", "file" if file else "-"]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, text=True, env=env)
    assert proc.stdout.readline().strip() == "locked"
    return proc


def stop(proc: subprocess.Popen) -> None:
    """Kill the holder (no clean-up runs in it: the lock ends with the process anyway)."""
    proc.kill()
    proc.wait()
