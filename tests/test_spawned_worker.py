"""tests/spawned_worker.py, the simulator tests' worker process: a call that hangs fails its test and is killed, an
idle worker closes at once, and no worker outlives the process that started it."""

import multiprocessing
import os
import time

import pytest
from spawned_worker import SpawnedWorker


def running(pid: int) -> bool:
    """Whether `pid` is a live process (a zombie, killed and not yet reaped, is not)."""
    try:
        with open(f"/proc/{pid}/stat") as stat:
            state = stat.read().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):  # reaped, or being reaped while read
        return False
    return state not in ("Z", "X")


def wait_until_gone(pid: int, seconds: float = 10.0) -> bool:
    """Whether `pid` ends within `seconds` (a killed process's pipes close a moment before it is a zombie)."""
    deadline = time.monotonic() + seconds
    while running(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    return not running(pid)


def start_a_worker_then_exit(pids) -> None:
    """In a process of its own: starts a SpawnedWorker, sends its pid, and exits without closing it."""
    worker = SpawnedWorker(timeout_s=60)
    pids.put(worker(os.getpid))
    pids.close()
    pids.join_thread()  # the pid is sent before the exit, which skips every clean-up
    os._exit(0)


def test_returns_raises_and_a_hung_call_kills_the_worker():
    worker = SpawnedWorker(timeout_s=1.5)
    try:
        first = worker(os.getpid)
        assert first != os.getpid() and running(first)
        with pytest.raises(ValueError, match="invalid literal"):
            worker(int, "x")  # the worker's exception, raised here
        assert worker(os.getpid) == first  # and the worker is still the same one
        started = time.monotonic()
        with pytest.raises(TimeoutError, match=r"time\.sleep\(30,\) did not return within 1\.5 s .* killed"):
            worker(time.sleep, 30)
        assert time.monotonic() - started < 10 and wait_until_gone(first, seconds=5)
        second = worker(os.getpid)  # the next call starts a fresh worker
        assert second != first and running(second)
    finally:
        started = time.monotonic()
        worker.close()
    assert time.monotonic() - started < 5 and wait_until_gone(second)  # an idle worker exits on its own


def test_closing_a_busy_worker_kills_it_rather_than_waiting():
    worker = SpawnedWorker(timeout_s=60)
    pid = worker(os.getpid)
    busy = worker._pool.submit(time.sleep, 60)  # as a call cut short by a test's failure leaves it
    while not busy.running():  # handed to the worker: shutting down no longer cancels it
        time.sleep(0.01)
    started = time.monotonic()
    worker.close(grace_s=0.5)
    assert time.monotonic() - started < 5 and wait_until_gone(pid, seconds=5)


def test_the_worker_dies_with_the_process_that_started_it():
    context = multiprocessing.get_context("spawn")
    pids = context.Queue()
    starter = context.Process(target=start_a_worker_then_exit, args=(pids,))
    starter.start()
    worker_pid = pids.get(timeout=60)
    starter.join(30)
    assert starter.exitcode == 0
    assert wait_until_gone(worker_pid), "the worker outlived the process that spawned it"
