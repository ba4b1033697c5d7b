"""A spawned worker process for a test module's MuJoCo work that can never hang the test session.

MuJoCo's EGL renderer and TensorFlow (which the data tests import into the pytest process) crash when they share a
process, so the simulator tests run their MuJoCo work in a worker of their own. A plain `ProcessPoolExecutor`
waits for a busy worker when it shuts down: one call that never returns would hold the module's teardown, and
with it the whole run, until CI's limit. Here a call that outlives its timeout kills the worker (the module's next
call gets a fresh one) and fails the test by name; closing never waits on a busy worker; and the worker dies with
the process that started it (Linux's parent-death signal), so a test process ended from outside (pytest's
faulthandler timeout, docs/development.md#test-tiers) leaves no orphan behind.
"""

from __future__ import annotations

import concurrent.futures
import ctypes
import multiprocessing
import multiprocessing.connection
import os
import signal
import sys

# How long close() lets an idle worker exit on its own before it is killed.
EXIT_GRACE_S = 10.0
_PR_SET_PDEATHSIG = 1  # prctl(2)


def _die_with_the_parent() -> None:
    """Worker initializer: SIGKILL this process when the process that spawned it exits (Linux only)."""
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)


class SpawnedWorker:
    """`worker(fn, *args)`: `fn(*args)` in one spawned process, returned or raised here.

    `fn` and its arguments must be picklable (module-level functions of an importable module, plain data). A call
    that takes longer than `timeout_s` raises TimeoutError naming the call, after the worker is killed.
    """

    def __init__(self, timeout_s: float):
        self.timeout_s = timeout_s
        self._pool: concurrent.futures.ProcessPoolExecutor | None = None
        self._pid: int | None = None

    def __call__(self, fn, *args):
        if self._pool is None:
            self._pool = concurrent.futures.ProcessPoolExecutor(
                1, mp_context=multiprocessing.get_context("spawn"), initializer=_die_with_the_parent)
            self._pid = self._pool.submit(os.getpid).result(timeout=self.timeout_s)
        future = self._pool.submit(fn, *args)
        try:
            return future.result(timeout=self.timeout_s)
        except concurrent.futures.TimeoutError:
            pid = self._pid
            self.close(grace_s=0.0)
            raise TimeoutError(f"{fn.__module__}.{fn.__qualname__}{args!r} did not return within {self.timeout_s} s "
                               f"in its spawned worker (pid {pid}), which was killed") from None

    def close(self, grace_s: float = EXIT_GRACE_S) -> None:
        """Stops the worker: it exits when idle; one still running after `grace_s` seconds is killed."""
        pool, pid = self._pool, self._pid
        self._pool = self._pid = None
        if pool is None:
            return
        # The pool's own thread reaps the worker too, so its end is read from its sentinel, not from join().
        process = next((child for child in multiprocessing.active_children() if child.pid == pid), None)
        pool.shutdown(wait=False, cancel_futures=True)
        if process is not None and not multiprocessing.connection.wait([process.sentinel], grace_s):
            process.kill()
            multiprocessing.connection.wait([process.sentinel], EXIT_GRACE_S)
