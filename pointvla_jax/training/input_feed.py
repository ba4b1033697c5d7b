"""Training batches made off the training thread: host batches → worker threads → device batches, in order.

    feed = InputFeed(raw_batches, make_transform, first_index=step, workers=2, ahead=2)
    with feed:
        for batch in feed:          # batch i is make_transform()(raw_i, first_index + i), on device
            state, metrics = step_fn(state, batch)
            feed.wait_seconds       # time this thread spent blocked on input so far

One reader thread pulls the host batches in order (a tf.data iterator is read
from one thread only) and hands batch i to the next free worker, which runs
the transform (the processor's image resize / normalise / patchify and
tokenisation, then the transfer to the devices). The consumer takes results in
the order they were read, at most `ahead` finished batches ahead of it, so
batch i is the same batch as the serial loop made and the numbers of a run,
resumed or not, do not depend on the worker count or on thread timing.
PIL's resize, numpy's bulk arithmetic and the device transfer release the GIL,
so the workers overlap each other and the compiled step.

Each worker gets its own transform from `make_transform()` (built on the
calling thread, so a failure shows there): the transform can keep per-thread
objects, such as its own copy of the processor, whose tokenizer is not
guaranteed to be safe to call from two threads at once.

An error in the reader or a worker comes out of `next()` on the consumer's
thread, with its traceback; `close()` (or leaving the `with` block) stops the
threads, and they are daemons, so an interrupted run never hangs on them.
`workers=0` runs the transform on the consumer's thread, in series with the
step: the loop as it was before this module, kept for comparison.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import CancelledError, Future
from typing import Any

logger = logging.getLogger(__name__)

Transform = Callable[[Any, int], Any]  # (host batch, batch index) → device batch
_END = object()  # the source is exhausted
_POLL_S = 0.05  # how often a blocked thread looks at the stop flag
_JOIN_TIMEOUT_S = 30.0


class InputFeed(Iterator):
    """The transformed batches of `source`, made by `workers` threads, in the order of `source`.

    Args:
      source: host batches, read in order from one thread.
      make_transform: called once per worker (once in all when `workers=0`), on the constructing
        thread; returns `transform(item, index) -> batch`.
      first_index: the index of the first item (the training step it feeds).
      workers: threads running the transform; 0 runs it inline on the consumer's thread.
      ahead: finished batches kept ready (>= 1; with `workers` more in progress).
      name: thread-name prefix (shows in stack dumps).
    """

    def __init__(self, source: Iterable, make_transform: Callable[[], Transform], *, first_index: int = 0,
                 workers: int = 2, ahead: int = 2, name: str = "input_feed"):
        if workers < 0:
            raise ValueError(f"workers={workers}: must be >= 0 (0: the transform runs on the training thread)")
        if ahead < 1:
            raise ValueError(f"ahead={ahead}: must be >= 1 (batches kept ready for the training thread)")
        self._source = iter(source)
        self._index = first_index
        self._wait_s = 0.0
        self._closed = False
        self._threads: list[threading.Thread] = []
        self.workers = workers
        if workers == 0:
            self._inline = make_transform()
            return
        transforms = [make_transform() for _ in range(workers)]
        self._stop = threading.Event()
        self._tasks: queue.Queue = queue.Queue(maxsize=workers)  # (index, item, future) or None
        self._ready: queue.Queue = queue.Queue(maxsize=ahead)  # futures in source order, then _END
        self._threads.append(threading.Thread(target=self._read, name=f"{name}_reader", daemon=True))
        for number, transform in enumerate(transforms):
            self._threads.append(threading.Thread(target=self._work, args=(transform,),
                                                  name=f"{name}_worker_{number}", daemon=True))
        for thread in self._threads:
            thread.start()

    @property
    def wait_seconds(self) -> float:
        """Seconds the consumer has spent in `next()` so far (with workers=0, the whole transform)."""
        return self._wait_s

    def __next__(self):
        if self._closed:
            raise StopIteration
        start = time.perf_counter()
        try:
            if self.workers == 0:
                item = next(self._source)
                batch = self._inline(item, self._index)
            else:
                future = self._ready.get()
                if future is _END:
                    self._closed = True
                    raise StopIteration
                batch = future.result()
        finally:
            self._wait_s += time.perf_counter() - start
        self._index += 1
        return batch

    def close(self) -> None:
        """Stops the threads and drops the batches not taken; safe to call twice, from `finally`."""
        if self._closed and not self._threads:
            return
        self._closed = True
        if self.workers == 0:
            return
        self._stop.set()
        for pending in (self._ready, self._tasks):  # unblock the reader and workers, drop their work
            _drain(pending)
        for thread in self._threads:
            thread.join(timeout=_JOIN_TIMEOUT_S)
            if thread.is_alive():  # a transform still running: a daemon, it cannot hold the process
                logger.warning("input feed: thread %s still running %.0f s after close", thread.name,
                               _JOIN_TIMEOUT_S)
        _drain(self._ready)
        self._threads = []

    def __enter__(self) -> InputFeed:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def _put(self, target: queue.Queue, value) -> bool:
        """Blocks until `value` is queued (True) or the feed is stopping (False)."""
        while not self._stop.is_set():
            try:
                target.put(value, timeout=_POLL_S)
                return True
            except queue.Full:
                continue
        return False

    def _read(self) -> None:
        index = self._index
        try:
            while not self._stop.is_set():
                try:
                    item = next(self._source)
                except StopIteration:
                    self._put(self._ready, _END)
                    return
                future: Future = Future()
                if not (self._put(self._tasks, (index, item, future)) and self._put(self._ready, future)):
                    return
                index += 1
        except BaseException as error:  # the source failed: the consumer raises it at this batch
            failed: Future = Future()
            failed.set_exception(error)
            self._put(self._ready, failed)
        finally:
            for _ in range(self.workers):  # no more tasks: each worker exits on its None
                self._put(self._tasks, None)

    def _work(self, transform: Transform) -> None:
        while not self._stop.is_set():
            try:
                task = self._tasks.get(timeout=_POLL_S)
            except queue.Empty:
                continue
            if task is None:
                return
            index, item, future = task
            if not future.set_running_or_notify_cancel():
                continue
            try:
                future.set_result(transform(item, index))
            except BaseException as error:
                future.set_exception(error)


def _drain(pending: queue.Queue) -> None:
    while True:
        try:
            value = pending.get_nowait()
        except queue.Empty:
            return
        future = value[2] if isinstance(value, tuple) else value
        if isinstance(future, Future) and not future.cancel() and future.done():
            try:
                future.exception(timeout=0)  # retrieved, so no "never retrieved" noise
            except (CancelledError, TimeoutError):
                pass
