"""Folder locks (:mod:`nemopose.locks`): one writer per folder, shared holders, and the
lock ending with its process."""

import os

import pytest

from lock_holder import hold_in_another_process, stop
from nemopose.locks import LOCK_FILE, FolderInUse, FolderLock


def test_a_second_process_is_refused_naming_the_holder_and_the_lock_ends_with_it(tmp_path):
    folder = tmp_path / "out"
    holder = hold_in_another_process(folder)
    try:
        with pytest.raises(FolderInUse, match=rf"{folder} is being written by process {holder.pid} on .*a test holder"):
            FolderLock.acquire(folder)
        with pytest.raises(FolderInUse, match=f"process {holder.pid}"):  # a shared holder is refused too
            FolderLock.acquire(folder, shared=True)
    finally:
        stop(holder)  # killed: no clean-up ran, the lock ended anyway
    with FolderLock.acquire(folder, what="me") as lock:
        assert (folder / LOCK_FILE).read_text() == f"process {os.getpid()} on {os.uname().nodename} (me)\n"
        with pytest.raises(FolderInUse, match=f"process {os.getpid()}"):  # one writer within a process too
            FolderLock.acquire(folder)
    assert lock.closed and (folder / LOCK_FILE).read_text() == ""


def test_shared_holders_hold_together_and_exclude_an_exclusive_one(tmp_path):
    folder = tmp_path / "out"
    first = hold_in_another_process(folder, shared=True)
    try:
        with FolderLock.acquire(folder, what="shard 1", shared=True):
            text = (folder / LOCK_FILE).read_text()
            assert f"process {first.pid} " in text and "(shard 1, shared)" in text
            with pytest.raises(FolderInUse, match=rf"by process {first.pid} on .*, process {os.getpid()} on "):
                FolderLock.acquire(folder)
        with pytest.raises(FolderInUse, match=f"process {first.pid}"):
            FolderLock.acquire(folder)
    finally:
        stop(first)
    FolderLock.acquire(folder).release()


def test_a_file_lock_sits_beside_the_file(tmp_path):
    out = tmp_path / "boxes.jsonl"
    holder = hold_in_another_process(out, file=True)
    try:
        assert (tmp_path / ".boxes.jsonl.lock").is_file()
        with pytest.raises(FolderInUse, match=rf"{out} is being written by process {holder.pid}"):
            FolderLock.acquire(out, file=True)
        FolderLock.acquire(tmp_path / "other.jsonl", file=True).release()  # another file of the folder is free
        FolderLock.acquire(tmp_path).release()  # and so is the folder
    finally:
        stop(holder)


def test_a_folder_made_for_a_lock_and_left_empty_is_removed(tmp_path):
    FolderLock.acquire(tmp_path / "new" / "out").release()
    assert not (tmp_path / "new" / "out").exists() and (tmp_path / "new").is_dir()
    with FolderLock.acquire(tmp_path / "kept"):
        (tmp_path / "kept" / "result.json").write_text("{}")
    assert sorted(p.name for p in (tmp_path / "kept").iterdir()) == [LOCK_FILE, "result.json"]
    (tmp_path / "there").mkdir()
    FolderLock.acquire(tmp_path / "there").release()  # not made by the lock: kept
    assert (tmp_path / "there").is_dir()


def test_a_forked_child_does_not_keep_the_lock(tmp_path):
    lock = FolderLock.acquire(tmp_path / "out")
    try:
        child = os.fork()
        if child == 0:  # a DataLoader worker, say
            os._exit(0 if lock.closed else 1)
        assert os.waitpid(child, 0)[1] == 0
        assert not lock.closed
    finally:
        lock.release()


def test_the_error_class_is_the_callers(tmp_path):
    with FolderLock.acquire(tmp_path):
        with pytest.raises(KeyError, match="being trained into by process"):
            FolderLock.acquire(tmp_path, doing="trained into", error=KeyError)


def test_a_lock_file_that_is_a_link_or_a_folder_is_refused_and_its_target_untouched(tmp_path):
    # a folder from others may hold .lock -> a file of yours; the holder line must not land in it
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me\n")
    run = tmp_path / "run"
    run.mkdir()
    (run / LOCK_FILE).symlink_to(victim)
    with pytest.raises(FolderInUse, match="symbolic link, not a lock file"):
        FolderLock.acquire(run)
    assert victim.read_text() == "keep me\n"
    other = tmp_path / "other"
    (other / LOCK_FILE).mkdir(parents=True)
    with pytest.raises(FolderInUse, match="not a regular file"):
        FolderLock.acquire(other)


def test_a_file_system_without_locks_writes_unlocked(tmp_path, monkeypatch, caplog):
    import errno
    import fcntl

    def no_locks(*args):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(fcntl, "flock", no_locks)
    with caplog.at_level("WARNING"):
        with FolderLock.acquire(tmp_path) as lock:
            assert lock.handle is None
    assert "without the lock" in caplog.text


# -- the commands: every one that writes a folder refuses a second writer -------------------


def _tiny_run(tmp_path):
    """A toy dataset with a test split and a NeMo run trained for one step on it."""
    from nemopose.engine import TrainConfig, train
    from nemopose.engine.toydata import write_toy_dataset
    from pose_oracle import add_test_splits

    root = add_test_splits(write_toy_dataset(tmp_path / "toy", 4, num_subtypes=2), levels=(("test", 0),))
    cfg = TrainConfig(
        data=str(root), category="box", backbone="resnet18", pretrained="none", feature_dim=16,
        decoder_channels=(32, 16), batch_size=4, epochs=1, max_steps=1, num_workers=0, num_clutter=32,
        remove_near_pix=6.0, device="cpu", progress=False, checkpoint_every=0,
    )  # fmt: skip
    train(cfg, tmp_path / "run")
    return root, tmp_path / "run"


def test_two_evaluate_processes_into_one_folder_the_second_is_refused_naming_the_first(tmp_path):
    """The attack of issue 28: a second ``evaluate`` with other settings into the --out of
    a running one used to exit 0 with the predictions of one and the settings of the other."""
    import subprocess
    import sys
    import time

    from click.testing import CliRunner

    from nemopose.cli import main

    root, run = _tiny_run(tmp_path)
    out = tmp_path / "out"
    common = ["evaluate", "--checkpoint", str(run), "--data", str(root), "--splits", "test", "--out", str(out)]
    common += ["--init-samples", "6", "--batch-size", "1", "--num-workers", "0", "--device", "cpu", "--no-progress"]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    first = subprocess.Popen(  # long: 10^8 refinement steps per image (it never finishes its first one)
        [sys.executable, "-m", "nemopose", *common, "--steps", "100000000"], env=env, stderr=subprocess.PIPE, text=True
    )
    try:
        deadline = time.monotonic() + 120
        while "nemopose evaluate" not in ((out / LOCK_FILE).read_text() if (out / LOCK_FILE).is_file() else ""):
            assert first.poll() is None, first.stderr.read()
            assert time.monotonic() < deadline, "the first evaluate did not take the lock"
            time.sleep(0.2)
        second = CliRunner().invoke(main, [*common, "--steps", "3"])
        assert second.exit_code == 1, second.output
        assert f"Error: {out} is being written by process {first.pid} on " in second.output
        assert "(nemopose evaluate)" in second.output and "Traceback" not in second.output
    finally:
        first.kill()
        first.wait()
    # the first one's end (killed before its first prediction) ends its lock: the folder is free
    again = CliRunner().invoke(main, [*common, "--steps", "3"])
    assert again.exit_code == 0 and "box test.given: solved 4, already done 0" in again.output, again.output


def test_synth_demo_and_prepare_refuse_a_folder_another_process_writes(tmp_path):
    from click.testing import CliRunner

    from nemopose.cli import main
    from nemopose.data.prepare.common import run_preparation

    out = tmp_path / "busy"
    holder = hold_in_another_process(out)
    try:
        message = f"Error: {out} is being written by process {holder.pid} on "
        for args in (
            ["synth", "--out", str(out), "--categories", "car", "--n-train", "1", "--n-test", "1", "--workers", "1"],
            ["demo", "--out", str(out), "--preset", "smoke", "--device", "cpu"],
        ):
            result = CliRunner().invoke(main, args)
            assert result.exit_code == 1 and message in result.output, (args, result.output)
        # every `nemopose prepare` converter writes through run_preparation
        with pytest.raises(FolderInUse, match=f"process {holder.pid} on .*a test holder"):
            run_preparation(kind="pascal3d", out=out, categories=[], tasks=[], created={})
        assert sorted(p.name for p in out.iterdir()) == [LOCK_FILE]  # nothing written
    finally:
        stop(holder)
