"""Closed-loop execution with a simulated inference delay (sim.execution.LatencyExecutor): what each method
executes at each step, when it queries, when the arm waits, and the seam metrics. No MuJoCo: a fake policy
whose action values name the chunk, the observation step and the row."""

import numpy as np
import pytest

from pointvla_jax.sim.execution import ExecutionConfig, LatencyExecutor, seam_metrics

HORIZON = 10


def drive(config: ExecutionConfig, steps: int = 20):
    """Runs `steps` control steps with a fake policy; returns (queries [(step, realtime)], per-step
    (chunk index, observed step, row) of the executed action or None while held, the executor)."""
    executor = LatencyExecutor(config)
    queries, executed = [], []
    for step in range(steps):
        if executor.needs_query(step):
            realtime = executor.realtime(step)
            index = len(queries)
            # dim 0 names the chunk, dim 1 the row
            chunk = np.stack([np.full(HORIZON, index, float), np.arange(HORIZON, dtype=float)], axis=1)
            executor.add_chunk(step, chunk)
            queries.append((step, realtime))
        action, source = executor.action(step)
        if source >= 0 and config.mode != "temporal_ensemble":  # the source names the executed chunk, at any
            assert source == int(action[0]), (step, source, action)  # count (the seam metrics count on it)
        executed.append(None if source < 0 else (int(action[0]), int(action[1])))
    return queries, executed, executor


def test_chunk_is_zero_delay_only():
    with pytest.raises(ValueError, match="assumes inference takes no time"):
        ExecutionConfig("chunk", inference_delay=2)
    queries, executed, executor = drive(ExecutionConfig("chunk", execute_steps=4))
    assert [q for q, _ in queries] == [0, 4, 8, 12, 16] and executor.waiting_steps == 0
    assert executed[:6] == [(0, 0), (0, 1), (0, 2), (0, 3), (1, 0), (1, 1)]


def test_sync_holds_the_arm_d_steps_per_chunk():
    queries, executed, executor = drive(ExecutionConfig("sync", execute_steps=4, inference_delay=2))
    # The first chunk is waited for at rest; every later one leaves the arm holding for d = 2 steps.
    assert [q for q, _ in queries] == [0, 4, 10, 16]
    assert executed[:12] == [(0, 0), (0, 1), (0, 2), (0, 3), None, None, (1, 0), (1, 1), (1, 2), (1, 3), None, None]
    assert executor.waiting_steps == 6  # steps 4, 5, 10, 11, 16, 17


def test_async_switches_at_row_d_and_never_waits():
    queries, executed, executor = drive(ExecutionConfig("async", execute_steps=4, inference_delay=2))
    # Every chunk executes s = 4 actions: the next observation is taken s - d = 2 steps after one starts.
    assert [q for q, _ in queries] == [0, 2, 6, 10, 14, 18] and executor.waiting_steps == 0
    assert all(e is not None for e in executed)
    # Chunk 1 (observed at step 2) arrives at step 4 and is executed from its row d = 2: chunk 0 ran meanwhile.
    assert executed[:12] == [
        (0, 0),
        (0, 1),
        (0, 2),
        (0, 3),
        (1, 2),
        (1, 3),
        (1, 4),
        (1, 5),
        (2, 2),
        (2, 3),
        (2, 4),
        (2, 5),
    ]
    assert [q[1] for q in queries] == [None] * 6  # no guidance outside rtc


def test_async_default_execution_horizon_is_h_minus_d():
    queries, executed, _ = drive(ExecutionConfig("async", inference_delay=3), steps=30)
    assert [q for q, _ in queries] == [0, 4, 11, 18, 25]
    with pytest.raises(ValueError, match="exceeds the chunk's 10 actions"):
        drive(ExecutionConfig("async", execute_steps=8, inference_delay=3))


def test_rtc_has_asyncs_timing_and_guides_toward_the_rows_still_to_come():
    queries, executed, executor = drive(
        ExecutionConfig("rtc", execute_steps=4, inference_delay=2, rtc_max_guidance=5.0, rtc_schedule="linear")
    )
    assert executed == drive(ExecutionConfig("async", execute_steps=4, inference_delay=2))[1]
    assert executor.waiting_steps == 0 and queries[0][1] is None  # nothing to agree with at the start
    step, realtime = queries[1]
    assert step == 2 and (realtime.delay, realtime.execute_horizon, realtime.max_guidance, realtime.schedule) == (
        2,
        4,
        5.0,
        "linear",
    )
    # Chunk 0's rows from the new observation's step on (rows 2..9), aligned to the new chunk's rows; its first
    # d are the ones executed at steps 2 and 3 while chunk 1 is computed.
    np.testing.assert_array_equal(realtime.previous_actions[:, 1], np.arange(2, 10))
    assert executed[2:4] == [(0, 2), (0, 3)]
    assert len(realtime.previous_actions) >= HORIZON - realtime.execute_horizon
    _, later = queries[2]
    np.testing.assert_array_equal(later.previous_actions[:, 0], 1)  # guided toward chunk 1, the executing one


def test_temporal_ensemble_with_a_delay_keeps_one_inference_in_flight():
    queries, executed, executor = drive(ExecutionConfig("temporal_ensemble", inference_delay=3), steps=12)
    # query_every 1, but the next query waits for the chunk in flight: observed at 1, usable from 4, ...
    assert [q for q, _ in queries] == [0, 1, 4, 7, 10] and executor.waiting_steps == 0
    executor = LatencyExecutor(ExecutionConfig("temporal_ensemble", inference_delay=3))
    executor.add_chunk(0, np.zeros((HORIZON, 1)))
    executor.action(0)
    executor.add_chunk(1, np.ones((HORIZON, 1)))
    assert executor.action(3)[0] == 0.0  # the chunk observed at step 1 is not usable before step 4
    action, source = executor.action(4)
    weights = np.exp(-0.01 * np.arange(2))
    np.testing.assert_allclose(action, weights @ [0.0, 1.0] / weights.sum())
    assert source == 1


def test_seam_metrics_separate_seams_from_steps_within_chunks():
    actions = np.array([[0.0], [0.1], [0.2], [0.2], [0.9], [1.0]])
    sources = np.array([0, 0, 0, -1, 1, 1])  # a held step, then chunk 1 from step 4
    out = seam_metrics(actions, sources)
    assert out["num_seams"] == 1
    np.testing.assert_allclose(out["max_seam_jump"], 0.7)  # from the held action to chunk 1's first
    np.testing.assert_allclose(out["median_chunk_step"], 0.1)
    assert seam_metrics(actions[:1], sources[:1])["num_seams"] == 0


@pytest.mark.parametrize(
    "config",
    [
        ExecutionConfig("chunk", execute_steps=3),
        ExecutionConfig("chunk"),
        ExecutionConfig("temporal_ensemble", query_every=2, decay=0.3),
        ExecutionConfig("sync", execute_steps=4),
        ExecutionConfig("async", execute_steps=4),
        ExecutionConfig("rtc", execute_steps=4),
    ],
    ids=["chunk3", "chunk", "ensemble", "sync0", "async0", "rtc0"],
)
def test_zero_delay_is_todays_executor(config):
    """At d = 0 the rollout's LatencyExecutor queries and executes what ActionExecutor did (chunk, ensemble),
    and sync / async / rtc are chunk execution."""
    from pointvla_jax.sim.execution import ActionExecutor

    reference_config = config if config.mode in ("chunk", "temporal_ensemble") else ExecutionConfig("chunk", 4)
    ours, reference = LatencyExecutor(config), ActionExecutor(reference_config)
    rng = np.random.default_rng(0)
    for step in range(25):
        assert ours.needs_query(step) == reference.needs_query(step), step
        if ours.needs_query(step):
            chunk = rng.normal(size=(HORIZON, 2))
            ours.add_chunk(step, chunk)
            reference.add_chunk(step, chunk)
        np.testing.assert_allclose(ours.action(step)[0], reference.action(step), rtol=1e-12, atol=0)
    assert ours.waiting_steps == 0


def test_ensemble_mean_is_acts_weighted_mean_and_exact_when_predictions_agree():
    from pointvla_jax.sim.execution import ensemble_mean

    rng = np.random.default_rng(0)
    predictions = rng.normal(size=(7, 14)).astype(np.float32)
    weights = np.exp(-0.01 * np.arange(7))
    np.testing.assert_allclose(ensemble_mean(predictions, 0.01), weights @ predictions / weights.sum(), rtol=1e-12)
    same = np.repeat(predictions[:1], 7, axis=0)
    naive = weights @ same.astype(np.float64) / weights.sum()
    assert np.array_equal(ensemble_mean(same, 0.01), predictions[0].astype(np.float64))
    assert not np.array_equal(naive, predictions[0])  # the plain formula rounds: a replay would drift
