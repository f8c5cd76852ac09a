"""Atomic writes (``nemopose.atomic``): whole files or none, with the umask's permissions."""

import os
import stat

import pytest
import torch

from nemopose.atomic import atomic_file, current_umask


@pytest.fixture
def umask_027():
    old = os.umask(0o027)
    yield
    os.umask(old)


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_current_umask_reads_the_mask_without_changing_it(umask_027, monkeypatch):
    assert current_umask() == 0o027
    assert current_umask() == 0o027  # still the same after reading it
    # without /proc/self/status: the mask when the module was imported
    import builtins

    import nemopose.atomic as atomic

    real_open = builtins.open

    def without_proc(file, *args, **kwargs):
        if str(file) == "/proc/self/status":
            raise OSError("no /proc here")
        return real_open(file, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", without_proc)
    assert current_umask() == atomic._UMASK_AT_IMPORT


def test_importing_reads_the_real_umask_and_leaves_it_as_it_was():
    import subprocess
    import sys

    code = "import os; os.umask(0o027); import nemopose.atomic as a; print(oct(a._UMASK_AT_IMPORT), oct(os.umask(0)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["0o27", "0o27"]


def test_a_file_system_that_refuses_chmod_still_gets_the_file_and_no_descriptor_leaks(tmp_path, monkeypatch):
    def refuse(fd, mode):
        raise PermissionError("EPERM")

    monkeypatch.setattr(os, "fchmod", refuse)
    open_fds = len(os.listdir("/proc/self/fd"))
    for k in range(5):
        with atomic_file(tmp_path / f"{k}.txt", "w") as fh:
            fh.write("x")
    assert sorted(p.read_text() for p in tmp_path.iterdir()) == ["x"] * 5
    assert len(os.listdir("/proc/self/fd")) == open_fds


def test_every_writer_gives_its_files_the_permissions_of_a_plain_open(tmp_path, umask_027):
    # mkstemp alone makes 0600 files, unreadable to the group on a shared machine
    from nemopose.data.format import atomic_write_text
    from nemopose.engine.checkpoint import save_checkpoint
    from nemopose.mesh import cuboid_mesh
    from nemopose.mesh.io import write_off

    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    atomic_write_text(tmp_path / "a.json", "{}")
    save_checkpoint(tmp_path / "run" / "step.pt", {"step": 1})
    mesh = cuboid_mesh(torch.tensor([-1.0, -1.0, -1.0]), torch.tensor([1.0, 1.0, 1.0]))
    write_off(mesh, tmp_path / "m.off")
    assert _mode(plain) == 0o640
    for path in ("a.json", "run/step.pt", "m.off"):
        assert _mode(tmp_path / path) == 0o640, path


def test_a_failed_write_leaves_the_old_file_and_no_temporary_file(tmp_path):
    path = tmp_path / "f.txt"
    with atomic_file(path, "w") as fh:
        fh.write("old")
    with pytest.raises(KeyboardInterrupt):
        with atomic_file(path, "w") as fh:
            fh.write("half of the new")
            raise KeyboardInterrupt
    assert path.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.txt"]
    with pytest.raises(ValueError, match="mode must be"):
        with atomic_file(path, "a"):
            pass


def test_a_full_disk_while_writing_names_the_file(tmp_path):
    import errno

    path = tmp_path / "metrics.json"
    path.write_text("old")
    with pytest.raises(OSError, match=r"No space left on device: '.*metrics\.json'") as info:
        with atomic_file(path, "w"):
            raise OSError(errno.ENOSPC, "No space left on device")  # what write() raises on a full disk
    assert info.value.errno == errno.ENOSPC and info.value.filename == str(path)
    assert path.read_text() == "old" and os.listdir(tmp_path) == ["metrics.json"]
    with pytest.raises(FileNotFoundError):  # one that names its file already stays as it is
        with atomic_file(path, "w"):
            open(tmp_path / "missing" / "x")
