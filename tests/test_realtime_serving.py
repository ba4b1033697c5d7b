"""Real-time chunking over the websocket server: the optional `realtime` request field (absent: today's
behaviour), the metadata that advertises it, the real policy through it equal to in process, and the
client-side runtime (`serve.runtime`) at 50 Hz over loopback with a fake robot."""

import re
import threading
import time

import jax
import numpy as np
import pytest

from pointvla_jax.models.sampling import RealtimeChunking
from pointvla_jax.policy.observation import example_observation
from pointvla_jax.serve.client import PolicyClient
from pointvla_jax.serve.runtime import LocalPolicy, RealtimeRuntime
from pointvla_jax.serve.server import PolicyServer

HORIZON, ACTION_DIM, STATE_DIM = 20, 3, 3
TIMEOUT = 30.0


class TickPolicy:
    """A `Policy`-like fake: chunk row i is state + i, so a runtime that executes row (tick − observed tick)
    of the chunk observed at that tick applies the tick's own number at every tick. Records each call's
    `realtime` and how many calls overlapped."""

    metadata = {
        "cameras": {},
        "state_dim": STATE_DIM,
        "action_dim": ACTION_DIM,
        "action_horizon": HORIZON,
        "point_cloud": None,
    }

    def __init__(self, latency: float = 0.0):
        self.latency, self.realtime, self.active, self.max_active = latency, [], 0, 0
        self._lock = threading.Lock()

    def sample(self, observation, rng=None, realtime=None):
        with self._lock:
            self.active += 1
            self.max_active = max(self.max_active, self.active)
        try:
            self.realtime.append(realtime)
            time.sleep(self.latency)
            state = np.asarray(observation["state"], np.float32)
            return (state[None, :] + np.arange(HORIZON, dtype=np.float32)[:, None]).astype(np.float32)
        finally:
            with self._lock:
                self.active -= 1


class PlainPolicy(TickPolicy):
    """The same without real-time chunking (no `realtime` parameter), as a policy of today."""

    def sample(self, observation, rng=None):
        return super().sample(observation, rng)


def test_the_field_is_optional_and_advertised():
    policy = TickPolicy()
    state = np.full(STATE_DIM, 7.0, np.float32)
    with PolicyServer(policy, default_prompt="go").running() as url, PolicyClient(url) as client:
        assert client.metadata["realtime_chunking"]["key"] == "realtime" and client.supports_realtime
        plain = client.sample({"state": state})
        assert policy.realtime[-1] is None  # absent: the policy is called as today
        previous = np.arange(12 * ACTION_DIM, dtype=np.float32).reshape(12, ACTION_DIM)
        guided = client.sample({"state": state}, realtime=RealtimeChunking(previous, 3, 8, 4.0, "linear"))
        np.testing.assert_array_equal(guided, plain)  # the fake ignores it; what it received:
        got = policy.realtime[-1]
        np.testing.assert_array_equal(got.previous_actions, previous)
        assert (got.delay, got.execute_horizon, got.max_guidance, got.schedule) == (3, 8, 4.0, "linear")
        # execute_horizon defaults to H − T' (the remainder is exactly the overlap), β to 10, schedule to exp.
        client.infer({"state": state, "realtime": {"previous_actions": previous, "delay": 2}})
        got = policy.realtime[-1]
        assert (got.delay, got.execute_horizon, got.max_guidance, got.schedule) == (2, HORIZON - 12, 10.0, "exp")
        for bad, words in (
            ({"delay": 2}, "missing ['previous_actions']"),
            ({"previous_actions": previous, "delay": 2.5}, "'realtime.delay' must be an int"),
            ({"previous_actions": previous, "delay": 2, "beta": 3}, "unknown field(s) ['beta']"),
        ):
            with pytest.raises(RuntimeError, match=re.escape(words)) as error:
                client.infer({"state": state, "realtime": bad})
            assert "bad request" in str(error.value)


def test_a_policy_without_it_is_served_as_before_and_refuses_the_field():
    with PolicyServer(PlainPolicy(), default_prompt="go").running() as url, PolicyClient(url) as client:
        assert client.metadata["realtime_chunking"] is None and not client.supports_realtime
        state = np.zeros(STATE_DIM, np.float32)
        assert client.sample({"state": state}).shape == (HORIZON, ACTION_DIM)
        with pytest.raises(RuntimeError, match="does not sample with real-time chunking"):
            client.infer({"state": state, "realtime": {"previous_actions": np.zeros((5, 3), np.float32), "delay": 1}})
        with pytest.raises(ValueError, match="does not advertise real-time chunking"):
            client.sample({"state": state}, realtime=RealtimeChunking(np.zeros((5, 3)), 1, 15))
        with pytest.raises(ValueError, match="use method='async'"):
            RealtimeRuntime(client, None, execute_horizon=5)


def test_real_policy_guided_through_the_server_equals_in_process():
    import tempfile

    from policy_helpers import write_random_export

    from configs import tiny
    from pointvla_jax.policy import Policy

    with tempfile.TemporaryDirectory() as root:
        policy = Policy.load(write_random_export(tiny.get_config(), f"{root}/export"), reasoning=False)
    horizon = policy.metadata["action_horizon"]
    obs = example_observation(policy.metadata, seed=1, prompt="lift the red box")
    key = jax.random.PRNGKey(4)
    previous = np.asarray(policy.sample(obs, rng=jax.random.PRNGKey(1)))[2:]
    realtime = RealtimeChunking(previous, 2, horizon - len(previous), 5.0)
    expected = policy.sample(obs, rng=key, realtime=realtime)
    with PolicyServer(policy, camera_map={"cam_high": "top"}).running() as url, PolicyClient(url) as client:
        np.testing.assert_array_equal(client.sample(obs, rng=key, realtime=realtime), expected)
        np.testing.assert_array_equal(client.sample(obs, rng=key), policy.sample(obs, rng=key))
    local = LocalPolicy(policy, rng=key)
    np.testing.assert_array_equal(
        local.infer({**obs, "realtime": {"previous_actions": previous, "delay": 2, "max_guidance": 5.0}})["actions"],
        expected,
    )


class FakeRobot:
    """openpi's environment convention; its state is the number of actions applied so far."""

    def __init__(self):
        self.applied = []

    def get_observation(self):
        return {"state": np.full(STATE_DIM, float(len(self.applied)), np.float32)}

    def apply_action(self, action):
        self.applied.append(np.asarray(action["actions"]).copy())


@pytest.mark.parametrize("method", ["rtc", "async"])
def test_runtime_keeps_50_hz_with_one_request_in_flight(method):
    """Inference takes 70 ms (3.5 ticks at 50 Hz): the loop keeps its rate, never starves, has one request in
    flight, measures d = 4 from the latency and sends it; every tick applies the action planned for it."""
    policy = TickPolicy(latency=0.07)
    robot = FakeRobot()
    with PolicyServer(policy, default_prompt="go").running() as url, PolicyClient(url) as client:
        policy.realtime.clear()
        runtime = RealtimeRuntime(client, robot, rate_hz=50, execute_horizon=8, method=method)
        report = runtime.run(num_steps=100)
    summary = report.summary(50)
    assert report.steps == 100 and len(robot.applied) == 100
    assert report.starved_steps == 0 and report.max_in_flight == 1 and policy.max_active == 1
    # The rate: the median tick is 20 ms. Late ticks: this machine is shared (a compile beside it stalls the loop
    # for ~100 ms, 5 ticks, now and then), so the bound is loose; a loop that waited for each 70 ms reply would be
    # late at ~4 ticks of each of its ~12 requests.
    assert 19.0 <= summary["median_period_ms"] <= 21.0, summary
    assert report.late_ticks <= 20, summary
    # Row (tick − observed tick) of the chunk observed at the tick: the tick's own number, at every tick.
    np.testing.assert_array_equal(np.stack(robot.applied)[:, 0], np.arange(100))
    assert np.all(report.latencies[1:] >= 0.07) and summary["requests"] >= 10
    # 70 ms and a round trip span at least 4 ticks of a loop on time; a reply used sooner means the loop fell
    # behind (the ticks it waited were slept late on a busy machine), and the tick that used it was late itself.
    assert np.sum(report.actual_delays < 4) <= report.late_ticks, (report.actual_delays, report.late_ticks)
    assert np.all(report.requested_delays[1:] >= 4)  # d from the measured latency
    sent = [r for r in policy.realtime if r is not None]
    if method == "rtc":
        # Every request after the first carries the field; the last one may still be in flight at the end.
        answered = len(report.requested_delays)
        assert len(sent) - answered in (0, 1), (len(sent), answered)
        assert [r.delay for r in sent[:answered]] == list(report.requested_delays)
        assert all(r.execute_horizon == 8 and len(r.previous_actions) >= HORIZON - 8 for r in sent)
    else:
        assert not sent
