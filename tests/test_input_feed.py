"""The training input feed: batch i in order whatever the threads do, bounded read-ahead, errors, shutdown."""

import itertools
import threading
import time

import numpy as np
import pytest

from pointvla_jax.training.input_feed import InputFeed


def feed_threads(name: str) -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith(name)]


def jittered(item, index, seconds=0.01):
    """A transform whose duration varies by item (workers finish out of order), tagged with its thread."""
    time.sleep(seconds * ((item * 7919) % 5))
    return {"item": item, "index": index, "thread": threading.current_thread().name}


@pytest.mark.parametrize("workers, ahead", [(0, 1), (1, 1), (3, 2)])
def test_batch_i_is_the_serial_transform_of_item_i(workers, ahead):
    with InputFeed(range(100, 130), lambda: jittered, first_index=7, workers=workers, ahead=ahead,
                   name=f"order_{workers}") as feed:
        out = list(feed)
    assert [(o["item"], o["index"]) for o in out] == [(100 + i, 7 + i) for i in range(30)]
    threads = {o["thread"] for o in out}
    if workers == 0:
        assert threads == {threading.current_thread().name}
    else:
        assert threads <= {f"order_{workers}_worker_{n}" for n in range(workers)}
    assert not feed_threads(f"order_{workers}")


def test_each_worker_gets_its_own_transform():
    made = []

    def make_transform():
        state = {"calls": 0}
        made.append(state)

        def transform(item, index):
            state["calls"] += 1
            return id(state)
        return transform

    with InputFeed(range(20), make_transform, workers=3, name="own") as feed:
        owners = set(feed)
    assert len(made) == 3 and owners <= {id(s) for s in made} and sum(s["calls"] for s in made) == 20


def test_read_ahead_is_bounded():
    read = []

    def source():
        for i in itertools.count():
            read.append(i)
            yield i

    workers, ahead = 2, 3
    with InputFeed(source(), lambda: lambda item, index: item, workers=workers, ahead=ahead, name="bounded") as feed:
        assert next(feed) == 0
        time.sleep(0.3)  # the threads fill every slot they have
        # Taken, ready, queued for the workers, in the workers' hands, and the one the reader holds.
        assert len(read) <= 1 + ahead + workers + workers + 1, len(read)
        assert [next(feed) for _ in range(5)] == [1, 2, 3, 4, 5]
    assert not feed_threads("bounded")


def test_a_transform_error_comes_out_at_its_batch_and_stops_the_threads():
    def transform(item, index):
        if item == 4:
            raise ValueError(f"sample {item}: prompt is 600 tokens, longer than max_length=512")
        return item

    feed = InputFeed(itertools.count(), lambda: transform, workers=2, name="failing")
    try:
        assert [next(feed) for _ in range(4)] == [0, 1, 2, 3]
        with pytest.raises(ValueError, match="sample 4: prompt is 600 tokens"):
            next(feed)
    finally:
        feed.close()
    assert not feed_threads("failing")
    feed.close()  # twice is harmless


def test_a_source_error_comes_out_after_the_batches_before_it():
    def source():
        yield from range(3)
        raise OSError("shard file vanished")

    with InputFeed(source(), lambda: lambda item, index: item * 10, workers=2, name="source_error") as feed:
        assert [next(feed) for _ in range(3)] == [0, 10, 20]
        with pytest.raises(OSError, match="shard file vanished"):
            next(feed)
    assert not feed_threads("source_error")


def test_close_mid_stream_leaves_no_thread_even_with_slow_transforms():
    slow = lambda: lambda item, index: time.sleep(0.05) or item  # noqa: E731
    feed = InputFeed(itertools.count(), slow, workers=2, ahead=2, name="interrupted")
    assert next(feed) == 0
    start = time.perf_counter()
    feed.close()
    assert time.perf_counter() - start < 5 and not feed_threads("interrupted")
    with pytest.raises(StopIteration):
        next(feed)


def test_wait_seconds_counts_the_time_blocked_on_input():
    def slow(item, index):
        time.sleep(0.05)
        return item

    with InputFeed(range(6), lambda: slow, workers=0) as inline:
        list(inline)
    assert inline.wait_seconds >= 6 * 0.05  # serial: every transform is waited for

    # ahead covers the 5 items left, so after a step long enough for 3 workers to prepare them all (0.1 s of
    # work; 1 s leaves room for a loaded machine) nothing is waited for but the hand-over.
    with InputFeed(range(6), lambda: slow, workers=3, ahead=5, name="overlapped") as feed:
        next(feed)
        time.sleep(1.0)
        waited = feed.wait_seconds
        rest = list(feed)
    assert rest == [1, 2, 3, 4, 5]
    assert feed.wait_seconds - waited < 0.5 * 5 * 0.05, feed.wait_seconds - waited


@pytest.mark.parametrize("workers, ahead, match", [(-1, 1, "workers=-1"), (2, 0, "ahead=0")])
def test_bad_sizes_are_named(workers, ahead, match):
    with pytest.raises(ValueError, match=match):
        InputFeed(range(3), lambda: lambda item, index: item, workers=workers, ahead=ahead)


def test_numpy_batches_come_back_unchanged():
    batches = [{"state": np.full((4, 14), i, np.float32)} for i in range(5)]
    with InputFeed(iter(batches), lambda: lambda b, index: {**b, "index": index}, workers=2, name="np") as feed:
        for i, batch in enumerate(feed):
            np.testing.assert_array_equal(batch["state"], batches[i]["state"])
            assert batch["index"] == i
