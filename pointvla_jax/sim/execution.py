"""Turning predicted action chunks into one action per control step, as ACT and DexVLA do, with or without
a (simulated) inference delay.

Modes (`ExecutionConfig.mode`):
  "chunk": query the policy, execute the first `execute_steps` actions of its chunk open
           loop, query again (DexVLA's default; None executes the whole chunk). Zero delay only.
  "temporal_ensemble": query every `query_every` steps and execute, at each step, the
           weighted mean of every chunk's prediction for that step, with weights
           exp(-decay * i), i = 0 for the oldest prediction (ACT's temporal ensembling,
           decay 0.01: older predictions weigh slightly more, which smooths the motion).
           With a delay d a chunk joins the mean d steps after its observation, and the next
           query waits for it (one inference in flight).
With `inference_delay` d > 0 the simulator runs on while a chunk is computed from the observation of d
steps ago (the first chunk of an episode is waited for: the robot starts at rest):
  "sync": the arm holds its last action for the d steps, then executes `execute_steps` s actions
          of the new chunk from its row 0 (it planned from a state the arm kept).
  "async": the next observation is taken s − d steps after a chunk starts; the chunk runs on until the
          new one arrives, then the new one takes over at its row d (no pause, a jump at the seam).
          s + d ≤ H; s unset is H − d.
  "rtc": as "async", and the new chunk is sampled with real-time chunking's guidance toward the
          previous chunk's remainder (`models.sampling.RealtimeChunking`: its first d rows are the
          ones that will have been executed; `rtc_max_guidance` β, `rtc_schedule`).
`LatencyExecutor` runs every mode; `ActionExecutor` is the zero-delay "chunk" / "temporal_ensemble" one.
"""

from __future__ import annotations

import dataclasses

import numpy as np

EXECUTION_MODES = ("chunk", "temporal_ensemble", "sync", "async", "rtc")
RTC_SCHEDULES = ("exp", "linear")


def checked_chunk(step: int, chunk) -> np.ndarray:
    """The (T, A) chunk a policy predicted at `step` as float64; a wrong shape or a NaN/inf value is refused."""
    chunk = np.asarray(chunk, np.float64)
    if chunk.ndim != 2 or chunk.shape[0] < 1:
        raise ValueError(f"a policy must return an action chunk of shape (T, action_dim), got {chunk.shape}")
    if not np.all(np.isfinite(chunk)):
        raise ValueError(f"the action chunk predicted at step {step} has NaN or inf values")
    return chunk


def ensemble_mean(predictions: np.ndarray, decay: float) -> np.ndarray:
    """ACT's temporal ensemble of (P, A) predictions for one step, oldest first: their mean weighted by
    exp(-decay * i), (A,) float64. Taken as the oldest plus the weighted mean of the others' differences from it,
    so that predictions that agree give that prediction exactly (a replayed demo's actions bit for bit)."""
    weights = np.exp(-decay * np.arange(len(predictions)))
    predictions = np.asarray(predictions, np.float64)
    return predictions[0] + weights @ (predictions - predictions[0]) / weights.sum()


@dataclasses.dataclass(frozen=True)
class ExecutionConfig:
    mode: str = "chunk"
    execute_steps: int | None = None
    query_every: int = 1
    decay: float = 0.01
    inference_delay: int = 0
    rtc_max_guidance: float = 10.0
    rtc_schedule: str = "exp"

    def __post_init__(self):
        if self.mode not in EXECUTION_MODES:
            raise ValueError(f"unknown execution mode {self.mode!r}; expected one of {EXECUTION_MODES}")
        if self.inference_delay < 0:
            raise ValueError(f"inference_delay must be >= 0 control steps, got {self.inference_delay}")
        if self.mode == "chunk" and self.inference_delay:
            raise ValueError(f"execution 'chunk' assumes inference takes no time; with inference_delay="
                             f"{self.inference_delay} choose sync, async, temporal_ensemble or rtc")
        if self.mode in ("async", "rtc") and self.execute_steps is not None \
                and self.execute_steps < self.inference_delay:
            raise ValueError(f"execution {self.mode!r}: execute_steps ({self.execute_steps}) must be >= "
                             f"inference_delay ({self.inference_delay}): a chunk is requested s - d steps after "
                             f"the previous one starts")
        if self.rtc_schedule not in RTC_SCHEDULES:
            raise ValueError(f"rtc_schedule: expected one of {RTC_SCHEDULES}, got {self.rtc_schedule!r}")
        if not self.rtc_max_guidance >= 0:
            raise ValueError(f"rtc_max_guidance must be >= 0, got {self.rtc_max_guidance}")
        if self.execute_steps is not None and self.execute_steps < 1:
            raise ValueError(f"execute_steps must be positive or None, got {self.execute_steps}")
        if self.query_every < 1:
            raise ValueError(f"query_every must be positive, got {self.query_every}")
        if self.decay < 0:
            raise ValueError(f"decay must be >= 0, got {self.decay}")


class ActionExecutor:
    """Holds the chunks predicted so far and gives the action of each step.

    Usage per step t: `if executor.needs_query(t): executor.add_chunk(t, policy.act(obs))`,
    then `executor.action(t)`. Steps must be visited in increasing order.
    """

    def __init__(self, config: ExecutionConfig):
        self.config = config
        self._chunks: list[tuple[int, np.ndarray]] = []  # (start step, (T, A) chunk), oldest first

    def reset(self) -> None:
        self._chunks = []

    def needs_query(self, step: int) -> bool:
        if not self._chunks:
            return True
        start, chunk = self._chunks[-1]
        if self.config.mode == "chunk":
            length = min(self.config.execute_steps or len(chunk), len(chunk))
            return step >= start + length
        return step - start >= self.config.query_every or step >= start + len(chunk)

    def add_chunk(self, step: int, chunk: np.ndarray) -> None:
        """Records a (T, A) float chunk predicted at `step` (its row 0 is for `step`)."""
        chunk = checked_chunk(step, chunk)
        if self.config.mode == "chunk":
            self._chunks = [(step, chunk)]
        else:
            self._chunks.append((step, chunk))

    def action(self, step: int) -> np.ndarray:
        """The (A,) float64 action to execute at `step`."""
        live = [(start, chunk) for start, chunk in self._chunks if start <= step < start + len(chunk)]
        self._chunks = [(s, c) for s, c in self._chunks if step < s + len(c)]  # expired chunks never return
        if not live:
            raise RuntimeError(f"no predicted action covers step {step}: query the policy first")
        if self.config.mode == "chunk":
            start, chunk = live[-1]
            return chunk[step - start]
        return ensemble_mean(np.stack([chunk[step - start] for start, chunk in live]), self.config.decay)


@dataclasses.dataclass
class _Chunk:
    index: int  # 0, 1, ... in the order of the episode's queries
    observed: int  # the step of its observation (its row 0)
    ready: int  # the first step it may be executed at
    origin: int  # the step its row 0 is executed at (observed, or ready where the arm held: sync)
    end: int  # the first step it is no longer executed at (for the replacing modes: until replaced)
    actions: np.ndarray  # (T, A) float64


class LatencyExecutor:
    """Every mode of `ExecutionConfig`, with its inference delay; see the module docstring.

    Usage per step t: `if executor.needs_query(t): executor.add_chunk(t, policy.act(obs, realtime=
    executor.realtime(t)))`, then `action, source = executor.action(t)`. Steps must be visited in increasing
    order. `source` is the index of the chunk the action comes from (the newest one in an ensemble), -1 while
    the arm holds; `waiting_steps` counts those steps.
    """

    def __init__(self, config: ExecutionConfig):
        self.config = config
        self.reset()

    def reset(self) -> None:
        self._chunks: list[_Chunk] = []
        self._num_chunks = 0  # chunks added this episode (`_chunks` keeps only the live ones)
        self._next_query = 0
        self._last_action: np.ndarray | None = None
        self.waiting_steps = 0

    @property
    def delay(self) -> int:
        return self.config.inference_delay

    def _executed(self, horizon: int) -> int:
        """s: the actions executed per chunk. Unset, all of a chunk, or for async / rtc the H − d rows that
        follow the d executed from the previous chunk while it was computed."""
        default = horizon - self.delay if self.config.mode in ("async", "rtc") else horizon
        return min(self.config.execute_steps or default, horizon)

    def needs_query(self, step: int) -> bool:
        return step >= self._next_query

    def realtime(self, step: int):
        """The `RealtimeChunking` of the query at `step` (previous actions in robot units), or None: not rtc,
        or no previous chunk."""
        if self.config.mode != "rtc" or not self._chunks:
            return None
        from pointvla_jax.models.sampling import RealtimeChunking  # jax only where rtc runs

        previous = self._chunks[-1]
        return RealtimeChunking(previous.actions[step - previous.observed:].astype(np.float32), self.delay,
                                self._executed(len(previous.actions)), self.config.rtc_max_guidance,
                                self.config.rtc_schedule)

    def add_chunk(self, step: int, chunk: np.ndarray) -> None:
        """Records a (T, A) float chunk whose observation was taken at `step` (its row 0 is for `step`)."""
        chunk = checked_chunk(step, chunk)
        mode, horizon = self.config.mode, len(chunk)
        executed = self._executed(horizon)
        delay = self.delay if self._chunks else 0  # the first chunk is waited for, at rest
        ready = step + delay
        if mode in ("async", "rtc") and self.delay + executed > horizon:
            raise ValueError(f"execution {mode!r}: inference_delay + execute_steps = {self.delay} + {executed} "
                             f"exceeds the chunk's {horizon} actions: lower execute_steps")
        if mode == "chunk":
            origin, end, self._next_query = step, step + executed, step + executed
        elif mode == "sync":
            origin, end, self._next_query = ready, ready + executed, ready + executed
        elif mode in ("async", "rtc"):
            origin, end, self._next_query = step, step + horizon, ready + executed - self.delay
        else:  # temporal_ensemble: one inference in flight
            origin, end = step, step + horizon
            self._next_query = min(max(step + self.config.query_every, ready), end)
        self._chunks.append(_Chunk(self._num_chunks, step, ready, origin, end, chunk))
        self._num_chunks += 1
        if mode != "temporal_ensemble":
            self._chunks = self._chunks[-2:]  # the executing one and the new one

    def action(self, step: int) -> tuple[np.ndarray, int]:
        """(the (A,) float64 action to execute at `step`, the index of its chunk or -1 while holding)."""
        if not self._chunks:
            raise RuntimeError(f"no predicted action covers step {step}: query the policy first")
        live = [c for c in self._chunks if c.ready <= step < c.end and step - c.origin < len(c.actions)]
        self._chunks = [c for c in self._chunks if step < c.end]
        if not live:
            if self._last_action is None:
                raise RuntimeError(f"no predicted action covers step {step}")
            self.waiting_steps += 1
            return self._last_action, -1
        if self.config.mode == "temporal_ensemble":
            action = ensemble_mean(np.stack([c.actions[step - c.origin] for c in live]), self.config.decay)
        else:
            action = live[-1].actions[step - live[-1].origin]
        self._last_action = action
        return action, live[-1].index


def seam_metrics(actions: np.ndarray, sources: np.ndarray) -> dict:
    """Smoothness of an executed (L, A) action sequence whose step i came from chunk `sources[i]` (-1: held).

    A step's size is the L2 norm of a_t − a_{t−1} over the action dims (robot units). Seams are the steps
    whose chunk differs from the previous executed one's (the jump from the last action before: held or
    not); the rest are steps within a chunk. Returns JSON-ready floats: max_seam_jump, mean_seam_jump,
    median_chunk_step, num_seams (0.0 where an episode has none).
    """
    actions, sources = np.asarray(actions, np.float64), np.asarray(sources)
    if len(actions) < 2:
        return {"max_seam_jump": 0.0, "mean_seam_jump": 0.0, "median_chunk_step": 0.0, "num_seams": 0}
    steps = np.linalg.norm(np.diff(actions, axis=0), axis=1)
    executed = sources >= 0
    # The chunk of the last executed step at or before each step (held steps keep the one before them).
    last_source = np.maximum.accumulate(np.where(executed, np.arange(len(sources)), -1))
    previous_source = np.where(last_source[:-1] >= 0, sources[np.maximum(last_source[:-1], 0)], -1)
    current = sources[1:]
    seam = executed[1:] & (current != previous_source)
    within = executed[1:] & ~seam
    seam_steps, chunk_steps = steps[seam], steps[within]
    return {"max_seam_jump": float(seam_steps.max(initial=0.0)),
            "mean_seam_jump": float(seam_steps.mean()) if len(seam_steps) else 0.0,
            "median_chunk_step": float(np.median(chunk_steps)) if len(chunk_steps) else 0.0,
            "num_seams": int(seam.sum())}
