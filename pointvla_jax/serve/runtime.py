"""A client-side control loop that never makes the robot wait for inference (docs/realtime_chunking.md).

    with PolicyClient("ws://server:8000") as policy:
        runtime = RealtimeRuntime(policy, robot, rate_hz=50, execute_horizon=25)   # method="rtc" by default
        report = runtime.run(num_steps=1000)

The loop runs at a fixed rate in the calling thread and applies one action per tick. One inference is in
flight at a time, in a background thread: every `execute_horizon` s ticks (or as soon as the previous reply
is in, if it took longer) it takes an observation and sends it with, under "rtc", the current chunk's
actions not yet executed and the delay d the reply is expected to take (the `realtime` request field,
`serve.observation`). d comes from the measured latency: ceil(slowest of the last `latency_window`
round trips / tick) + `margin_steps`, at most s. When a reply arrives, its row (tick − observation's tick)
is the next action: the rows the robot executed meanwhile are skipped, whatever d was guessed. The loop
applies the current chunk's actions until then, and holds the last one only if the chunk runs out
(`RuntimeReport.starved_steps`; none when d + s ≤ H).

Conventions are openpi's: `policy.infer(observation: dict) -> {"actions": (H, A), ...}` (this package's
`PolicyClient`, openpi's websocket client, or `LocalPolicy` around an in-process `Policy`);
`environment.get_observation() -> dict` and `environment.apply_action({"actions": (A,) float32})`. The
first chunk is waited for before the first tick (the robot starts at rest).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import math
import time
from collections import deque

import numpy as np

from pointvla_jax.serve.observation import REALTIME_KEY

RUNTIME_METHODS = ("rtc", "async")


@dataclasses.dataclass
class RuntimeReport:
    """What a `RealtimeRuntime.run` measured (seconds are wall clock, `time.monotonic`).

    Attributes:
      steps: ticks run (actions applied).
      tick_times: (steps,) float64 seconds since the loop's start at which each action was applied.
      latencies: (R,) float64 round-trip seconds of each inference, the first (waited for) included.
      requested_delays: (R − 1,) int the d sent with each request after the first (the runtime's guess).
      actual_delays: (R − 1,) int ticks from each observation to the tick its reply was first used at.
      starved_steps: ticks that held the last action because the chunk had run out.
      late_ticks: ticks applied more than half a period after their deadline.
      max_in_flight: the most inferences in flight at once (1 by construction; measured, not assumed).
    """

    steps: int
    tick_times: np.ndarray
    latencies: np.ndarray
    requested_delays: np.ndarray
    actual_delays: np.ndarray
    starved_steps: int
    late_ticks: int
    max_in_flight: int

    def summary(self, rate_hz: float) -> dict:
        """JSON-ready medians and counts."""
        periods = np.diff(self.tick_times)
        return {
            "steps": self.steps,
            "rate_hz": rate_hz,
            "median_period_ms": float(np.median(periods) * 1e3) if len(periods) else 0.0,
            "max_period_ms": float(periods.max() * 1e3) if len(periods) else 0.0,
            "median_latency_ms": float(np.median(self.latencies) * 1e3),
            "requests": len(self.latencies),
            "median_actual_delay": float(np.median(self.actual_delays)) if len(self.actual_delays) else 0.0,
            "starved_steps": self.starved_steps,
            "late_ticks": self.late_ticks,
            "max_in_flight": self.max_in_flight,
        }


class LocalPolicy:
    """openpi's `infer(observation) -> {"actions"}` over an in-process `Policy` (its `realtime` field becomes
    `Policy.sample`'s `realtime`)."""

    def __init__(self, policy, rng=None):
        self.policy = policy
        self.metadata = {**policy.metadata, "realtime_chunking": {"key": REALTIME_KEY}}
        self._rng = rng

    def infer(self, observation: dict) -> dict:
        from pointvla_jax.serve.observation import RequestAdapter

        request = dict(observation)
        realtime = RequestAdapter.realtime(request, int(self.policy.metadata["action_horizon"]))
        request.pop(REALTIME_KEY, None)
        return {"actions": np.asarray(self.policy.sample(request, rng=self._rng, realtime=realtime), np.float32)}


class RealtimeRuntime:
    """A fixed-rate loop over `environment` with one `policy.infer` in flight (see the module docstring).

    Args:
      policy: openpi's `infer` convention; under "rtc" its `metadata` (where it has one) must advertise
        "realtime_chunking".
      environment: `get_observation()` and `apply_action({"actions": action})`.
      rate_hz: control rate (ALOHA: 50).
      execute_horizon: s, ticks between observations while replies come in time (d + s ≤ H: no starving).
      method: "rtc" (guided toward the unexecuted actions) or "async" (the same timing, plain chunks).
      max_guidance, schedule: real-time chunking's β and prefix weights.
      latency_window, margin_steps: d = ceil(max of the last `latency_window` latencies × rate) + margin.
    """

    def __init__(
        self,
        policy,
        environment,
        *,
        rate_hz: float = 50.0,
        execute_horizon: int,
        method: str = "rtc",
        max_guidance: float = 10.0,
        schedule: str = "exp",
        latency_window: int = 10,
        margin_steps: int = 0,
    ):
        if method not in RUNTIME_METHODS:
            raise ValueError(f"RealtimeRuntime.method: expected one of {RUNTIME_METHODS}, got {method!r}")
        if not rate_hz > 0:
            raise ValueError(f"RealtimeRuntime.rate_hz: expected > 0, got {rate_hz}")
        if execute_horizon < 1 or latency_window < 1 or margin_steps < 0:
            raise ValueError(
                f"RealtimeRuntime: execute_horizon ({execute_horizon}) and latency_window "
                f"({latency_window}) must be >= 1, margin_steps ({margin_steps}) >= 0"
            )
        metadata = getattr(policy, "metadata", None)
        if method == "rtc" and isinstance(metadata, dict) and not metadata.get("realtime_chunking"):
            raise ValueError(
                "RealtimeRuntime(method='rtc'): the policy's metadata does not advertise "
                "'realtime_chunking' (an older server, or openpi's): use method='async'"
            )
        self.policy, self.environment = policy, environment
        self.rate_hz, self.period = float(rate_hz), 1.0 / float(rate_hz)
        self.execute_horizon, self.method = int(execute_horizon), method
        self.max_guidance, self.schedule = float(max_guidance), schedule
        self.margin_steps = int(margin_steps)
        self._latencies: deque[float] = deque(maxlen=int(latency_window))

    def delay_estimate(self) -> int:
        """d for the next request: ticks the slowest recent round trip spans, plus the margin, at most s."""
        if not self._latencies:
            return 0
        ticks = math.ceil(max(self._latencies) / self.period - 1e-9)
        return int(min(ticks + self.margin_steps, self.execute_horizon))

    def _infer(self, request: dict) -> tuple[np.ndarray, float]:
        started = time.monotonic()
        actions = np.asarray(self.policy.infer(request)["actions"], np.float32)
        if actions.ndim != 2 or len(actions) < 1 or not np.all(np.isfinite(actions)):
            raise ValueError(f"the policy returned actions of shape {actions.shape} (expected finite (H, A))")
        return actions, time.monotonic() - started

    def _request(self, chunk: np.ndarray | None, row: int) -> tuple[dict, int]:
        request = dict(self.environment.get_observation())
        delay = self.delay_estimate()
        if self.method == "rtc" and chunk is not None:
            remaining = chunk[row:]
            horizon = len(chunk)
            # The guidance needs H − s rows to compare with: pad a short remainder with its last row.
            if len(remaining) < horizon - self.execute_horizon:
                remaining = np.concatenate(
                    [remaining, np.repeat(chunk[-1:], horizon - self.execute_horizon - len(remaining), axis=0)]
                )
            request[REALTIME_KEY] = {
                "previous_actions": remaining.astype(np.float32),
                "delay": delay,
                "execute_horizon": self.execute_horizon,
                "max_guidance": self.max_guidance,
                "schedule": self.schedule,
            }
        return request, delay

    def run(self, num_steps: int) -> RuntimeReport:
        """Runs `num_steps` ticks; returns what it measured. An inference error is raised here."""
        if num_steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {num_steps}")
        worker = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="runtime-inference")
        in_flight, max_in_flight = 0, 0
        try:
            request, _ = self._request(None, 0)
            chunk, latency = worker.submit(self._infer, request).result()  # at rest: the first is waited for
            self._latencies.append(latency)
            latencies, requested, actual = [latency], [], []
            origin = 0  # the tick the chunk's row 0 belongs to
            pending: tuple[concurrent.futures.Future, int, int] | None = None  # (future, observed tick, d sent)
            next_request, last_action, starved, late = self.execute_horizon, None, 0, 0
            times = np.zeros(num_steps)
            start = time.monotonic()
            for tick in range(num_steps):
                deadline = start + tick * self.period
                now = time.monotonic()
                if now < deadline:
                    time.sleep(deadline - now)
                if pending is not None and pending[0].done():
                    future, observed, delay = pending
                    chunk, latency = future.result()
                    in_flight -= 1
                    pending, origin = None, observed
                    self._latencies.append(latency)
                    latencies.append(latency)
                    requested.append(delay)
                    actual.append(tick - observed)
                if pending is None and tick >= next_request:
                    request, delay = self._request(chunk, tick - origin)
                    in_flight += 1
                    max_in_flight = max(max_in_flight, in_flight)
                    pending = (worker.submit(self._infer, request), tick, delay)
                    next_request = tick + self.execute_horizon
                row = tick - origin
                if row < len(chunk):
                    last_action = chunk[row]
                else:  # the reply is later than the chunk is long: hold (counted, never silent)
                    starved += 1
                self.environment.apply_action({"actions": last_action})
                applied = time.monotonic()
                times[tick] = applied - start
                late += applied - deadline > self.period / 2
            if pending is not None:
                pending[0].result()  # surface an error of the last request; its chunk is not used
        finally:
            worker.shutdown(wait=True)
        return RuntimeReport(
            steps=num_steps,
            tick_times=times,
            latencies=np.asarray(latencies),
            requested_delays=np.asarray(requested, int),
            actual_delays=np.asarray(actual, int),
            starved_steps=starved,
            late_ticks=int(late),
            max_in_flight=max_in_flight,
        )
