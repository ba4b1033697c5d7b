"""One run per directory (`pointvla_jax.core.run_lock`): a second writer is refused at once, naming the first.

The first run is played by this test process holding the lock (or by a child killed with SIGKILL), so
no case trains a model: a refused train.py stops before it reads or writes anything of the workdir.
"""

import os
import signal
import subprocess
import sys
import textwrap

import pytest
from train_runs import run_train, subprocess_env

from pointvla_jax.core.run_lock import LOCK_FILE, DirectoryBusyError, DirectoryLock
from pointvla_jax.policy.checkpoint import save_params


def test_a_second_lock_is_refused_naming_the_holder_and_freed_on_release(tmp_path):
    first = DirectoryLock.for_workdir(str(tmp_path / "w"), "train.py").acquire()
    with pytest.raises(DirectoryBusyError, match=rf"in use by train.py \(pid {os.getpid()} on host "):
        DirectoryLock.for_workdir(str(tmp_path / "w"), "eval.py").acquire()
    first.release()
    with DirectoryLock.for_workdir(str(tmp_path / "w"), "eval.py") as second:
        assert second.held


@pytest.mark.e2e
def test_a_killed_holder_leaves_nothing_to_clean(tmp_path):
    holder = textwrap.dedent(f"""
        import sys, time
        from pointvla_jax.core.run_lock import DirectoryLock
        held = DirectoryLock.for_workdir({str(tmp_path)!r}, "holder").acquire()  # kept: a dropped lock closes
        print("held", flush=True)
        time.sleep(600)
    """)
    child = subprocess.Popen([sys.executable, "-c", holder], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "held"
        with pytest.raises(DirectoryBusyError, match=f"pid {child.pid}"):
            DirectoryLock.for_workdir(str(tmp_path), "second").acquire()
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()
    with DirectoryLock.for_workdir(str(tmp_path), "second"):
        pass  # the kernel released the dead process's lock; its file stays and names no one


def test_an_output_being_written_is_refused_to_a_second_writer(tmp_path, tiny_config):
    out = str(tmp_path / "converted")
    with DirectoryLock.for_output(out, "convert"):
        with pytest.raises(DirectoryBusyError, match="in use by convert"):
            save_params(out, {"w": [0.0]}, tiny_config)
        assert os.listdir(tmp_path) == [f".converted{LOCK_FILE}"]  # beside the output, not in it
    assert os.listdir(tmp_path) == []  # removed when the write ends: nothing is left beside the output
    save_params(out, {"w": [0.0]}, tiny_config)  # the next writer takes it
    assert os.listdir(tmp_path) == ["converted"]


def test_an_output_lock_removed_by_its_holder_is_not_taken_on_the_unlinked_file(tmp_path):
    out = str(tmp_path / "export")
    first = DirectoryLock.for_output(out, "first").acquire()
    stale = open(first.path)  # a second writer that opened the file just before the first one released it
    first.release()
    second = DirectoryLock.for_output(out, "second")
    assert not os.path.exists(second.path)
    original_open = open

    def open_the_stale_file_first(path, *args, **kwargs):
        # The second writer's first attempt gets the removed file (as the race would give it), then the real one.
        return stale if path == second.path and not stale.closed else original_open(path, *args, **kwargs)

    import builtins

    builtins.open = open_the_stale_file_first
    try:
        second.acquire()
    finally:
        builtins.open = original_open
    assert stale.closed and second.held and os.path.isfile(second.path)  # retried on the file now at the path
    second.release()


def _snapshot(directory) -> dict:
    """path → bytes of every file under `directory` (except the lock file)."""
    files = {}
    for root, _, names in os.walk(directory):
        for name in names:
            if name != LOCK_FILE:
                with open(os.path.join(root, name), "rb") as handle:
                    files[os.path.relpath(os.path.join(root, name), directory)] = handle.read()
    return files


def test_train_into_a_held_workdir_is_refused_before_reading_it_in_process(tmp_path):
    import configs.tiny
    from pointvla_jax.training.loop import train

    workdir = tmp_path / "w"
    (workdir / "checkpoints" / "2").mkdir(parents=True)
    (workdir / "metrics.jsonl").write_text('{"step": 2, "split": "train", "loss": 0.9}\n')
    before = _snapshot(workdir)
    config = configs.tiny.get_config()
    config.workdir, config.data.datasets.main.path = str(workdir), str(tmp_path / "no_dataset_read")
    with DirectoryLock.for_workdir(str(workdir), "train.py"):
        with pytest.raises(DirectoryBusyError, match=rf"{workdir} is in use by train.py \(pid {os.getpid()} on host"):
            train(config)
    assert _snapshot(workdir) == before


@pytest.mark.e2e
@pytest.mark.parametrize("command", ["identical", "resume_with_more_steps"])
def test_train_into_a_running_workdir_exits_at_once_naming_the_run(tmp_path, command):
    workdir = tmp_path / "w"
    (workdir / "checkpoints" / "2").mkdir(parents=True)  # the running run's state so far
    (workdir / "metrics.jsonl").write_text(
        '{"step": 1, "split": "train", "loss": 1.0}\n{"step": 2, "split": "train", "loss": 0.9}\n'
    )
    (workdir / "config.json").write_text("{}")
    before = _snapshot(workdir)
    overrides = ["--config.num_steps=44"] if command == "resume_with_more_steps" else ["--config.num_steps=40"]
    with DirectoryLock.for_workdir(str(workdir), "train.py"):
        # No dataset named: the quick start would write its synthetic dataset into the workdir first.
        refused = run_train(workdir, "", *overrides, env=subprocess_env(), timeout=300)
    assert refused.returncode == 1, refused.stderr[-4000:]
    assert f"{workdir} is in use by train.py (pid {os.getpid()}" in refused.stderr
    assert "Traceback" not in refused.stderr
    assert _snapshot(workdir) == before and not (workdir / "synthetic_data").exists()
