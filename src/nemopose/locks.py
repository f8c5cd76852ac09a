"""Folder locks: one writer per output folder, shared by every layer.

Every command that writes a folder holds ``<folder>/.lock`` for its whole run (``train``
its run folder, ``evaluate`` and ``baseline evaluate``, ``infer``, ``visualize``,
``prepare``, ``synth``, ``demo`` and ``import release`` their ``--out``; ``detect``, which
writes one file, ``.<name>.lock`` beside it), so that a second command into the same
folder is refused, naming the process that holds it, rather than mixing its files with
the first one's. The lock is ``fcntl.flock`` on that file: it ends with its process,
however the process ends, and the file names the holder (``process <pid> on <host>
(<what>)``). Shared holders (the manual shards of one ``evaluate``, several processes
filling one folder on purpose) may hold it together; an exclusive one excludes all others.

A file system without ``flock`` (some network and FUSE mounts) works unlocked, with a
warning; so does Windows (no ``fcntl``). A second lock of the same folder is refused
within one process too (two threads, two calls). A process forked while holding locks
(a DataLoader or preparation worker) closes its copies, so that a worker kept alive by
an error's traceback cannot keep a folder locked.
"""

from __future__ import annotations

import logging
import os
import socket
from pathlib import Path

__all__ = ["LOCK_FILE", "FolderInUse", "FolderLock", "lock_file_for"]

log = logging.getLogger(__name__)

#: The lock file of a folder (every "is this folder empty?" check leaves it out).
LOCK_FILE = ".lock"


class FolderInUse(ValueError):
    """Another process writes the folder; the message names the folder and the holder."""


def lock_file_for(path, *, file: bool = False) -> Path:
    """The lock of a folder (``<folder>/.lock``) or, with ``file``, of one output file
    (``.<name>.lock`` beside it)."""
    path = Path(path)
    return path.with_name(f".{path.name}.lock") if file else path / LOCK_FILE


#: The locks this process holds.
_HELD: set[FolderLock] = set()


def _close_inherited_locks() -> None:
    for lock in list(_HELD):
        if lock.handle is not None:
            lock.handle.close()
    _HELD.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_close_inherited_locks)


class FolderLock:
    """A held lock (:meth:`acquire`), until :meth:`release` (or the end of its ``with``
    block, or of the process).

    Attributes:
        path: the lock file; handle: its open file (None: held without a lock, where
            the file system has none); made_folder: whether the folder was made for it;
        shared: whether other shared holders may hold it too.
    """

    def __init__(self, path: Path, handle, *, made_folder: bool = False, shared: bool = False):
        self.path, self.handle, self.made_folder, self.shared = path, handle, made_folder, shared

    @property
    def closed(self) -> bool:
        return self.handle is None or self.handle.closed

    @classmethod
    def acquire(
        cls,
        path,
        *,
        what: str = "nemopose",
        doing: str = "written",
        shared: bool = False,
        file: bool = False,
        error: type[Exception] = FolderInUse,
    ) -> FolderLock:
        """Lock the folder ``path`` (created when missing), or with ``file`` the output file
        ``path`` (its folder created), for this process.

        Args:
            what: what the holder does, written into the lock file (e.g. "nemopose evaluate").
            doing: the refusal's verb: "<folder> is being <doing> by <holder>".
            shared: hold it together with other shared holders (exclusive otherwise).
            error: the exception class of the refusal (called with the message).
        Raises:
            ``error``: another process holds the lock (exclusively, or at all when this one
            asks for it exclusively); the message names the holder.
        """
        path = Path(path)
        target = path.parent if file else path
        lock_path = lock_file_for(path, file=file)
        if target.exists() and not target.is_dir():
            raise error(f"{target} is a file, not a folder")
        made = not target.exists()
        try:
            import fcntl
        except ImportError:  # pragma: no cover - Windows: no advisory locks
            target.mkdir(parents=True, exist_ok=True)
            return cls(lock_path, None)
        line = f"process {os.getpid()} on {socket.gethostname()} ({what}{', shared' if shared else ''})\n"
        for _ in range(10):  # until the file locked is the one at the path (a releaser may unlink it)
            target.mkdir(parents=True, exist_ok=True)
            try:
                handle = _open_lock_file(lock_path)
            except FileNotFoundError:  # a releaser removed the folder it had made meanwhile
                continue
            except _NotALockFile as err:
                raise error(str(err)) from None
            try:
                got = _lock(fcntl, handle, shared)
            except OSError as err:  # a file system without flock (some Lustre, NFS and FUSE mounts)
                handle.close()
                log.warning("cannot lock %s (%s); writing %s without the lock", lock_path, err, target)
                return cls(lock_path, None, made_folder=made)
            if got is None:
                holder = _holders(handle)
                handle.close()
                raise error(f"{path} is being {doing} by {holder}; wait for it to end or stop it")
            if _same_file(handle, lock_path):
                break
            handle.close()
        else:  # pragma: no cover - another process keeps replacing the file
            raise error(f"{lock_path}: cannot lock it: the file keeps being replaced")
        if got == "exclusive":
            handle.truncate(0)
            handle.write(line)
            handle.flush()
            if shared:  # now others may join
                got = _lock(fcntl, handle, shared=True, convert=True)
                if got is None:
                    holder = _holders(handle)
                    handle.close()
                    raise error(f"{path} is being {doing} by {holder}; wait for it to end or stop it")
        else:  # shared with holders already there: add this one
            handle.seek(0, os.SEEK_END)
            handle.write(line)
            handle.flush()
        lock = cls(lock_path, handle, made_folder=made, shared=shared)
        _HELD.add(lock)
        return lock

    def release(self) -> None:
        """Release the lock. The last holder empties the lock file; a folder this lock made,
        left holding nothing but the lock file (its command failed before writing
        anything), is removed."""
        if self.handle is None or self.handle.closed:
            self.handle = None
            return
        _HELD.discard(self)
        if self.shared and not _last_holder(self.handle):  # the others' lines stay
            self.handle.close()
            self.handle = None
            return
        folder = self.path.parent
        empty = False
        try:
            empty = self.made_folder and [p.name for p in folder.iterdir()] == [self.path.name]
        except OSError:
            pass
        if empty:
            self.path.unlink(missing_ok=True)  # while still holding it: a process that opens it now makes a new one
        else:
            try:
                self.handle.truncate(0)
            except OSError:  # pragma: no cover - a read-only or vanished file: the holder line stays
                pass
        self.handle.close()  # releases the lock
        self.handle = None
        if empty:
            try:
                folder.rmdir()
            except OSError:  # someone started writing there meanwhile
                pass

    def __enter__(self) -> FolderLock:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


class _NotALockFile(OSError):
    """The lock file's path holds something else (a symbolic link, a folder, a device)."""


def _open_lock_file(lock_path: Path):
    """The lock file opened for reading and appending, made when missing. A symbolic link is
    never followed (a folder from others may hold ``.lock`` -> a file of yours, which the
    holder line would overwrite) and only a regular file is taken."""
    import stat

    flags = os.O_RDWR | os.O_CREAT | os.O_APPEND | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(lock_path, flags, 0o644)
    except OSError:
        if lock_path.is_symlink():  # O_NOFOLLOW's ELOOP
            raise _NotALockFile(f"{lock_path} is a symbolic link, not a lock file; remove it") from None
        if lock_path.exists() and not lock_path.is_file():
            raise _NotALockFile(f"{lock_path} is not a regular file; remove it") from None
        raise
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise _NotALockFile(f"{lock_path} is not a regular file; remove it")
    return os.fdopen(fd, "a+", encoding="utf-8")


def _lock(fcntl, handle, shared: bool, convert: bool = False) -> str | None:
    """Try to lock ``handle``: "exclusive" or "shared" (what it got), or None when another
    process holds it. A shared request first tries for the whole lock (so that the first
    holder starts the holders' list afresh) unless it ``convert``s one it holds."""
    modes = [("shared", fcntl.LOCK_SH)] if convert else [("exclusive", fcntl.LOCK_EX)]
    if shared and not convert:
        modes.append(("shared", fcntl.LOCK_SH))
    for name, mode in modes:
        try:
            fcntl.flock(handle, mode | fcntl.LOCK_NB)
            return name
        except BlockingIOError:
            continue
    return None


def _holders(handle) -> str:
    """Who holds a lock, from its file: its holders' lines, or "another process"."""
    try:
        handle.seek(0)
        lines = [line.strip() for line in handle.read().split("\n") if line.strip()]
    except (OSError, UnicodeDecodeError):
        lines = []
    return ", ".join(dict.fromkeys(lines)) or "another process"


def _same_file(handle, path: Path) -> bool:
    """Whether ``handle`` is still the file at ``path`` (not unlinked by a releasing holder)."""
    try:
        mine, there = os.fstat(handle.fileno()), os.stat(path)
    except OSError:
        return False
    return (mine.st_dev, mine.st_ino) == (there.st_dev, there.st_ino)


def _last_holder(handle) -> bool:
    """Whether a shared holder is the last one (it can take the lock whole)."""
    import fcntl

    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except OSError:
        return False
