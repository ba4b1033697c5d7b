"""A client of the policy server that is a `pointvla_jax.policy.BasePolicy`, as `Policy` is, so a robot loop or
`eval.py` can swap an in-process policy for a remote one.

    with PolicyClient("ws://localhost:8000") as policy:
        policy.metadata                           # what the server sent on connect
        actions = policy.sample(observation, rng=key)   # np.float32 (horizon, action_dim), robot units
        reply = policy.infer(observation)         # the whole reply: {"actions", "server_timing"}

`rng` (a `jax.random.PRNGKey`, or its uint32 (2,) key data) travels in the request under the
key "rng", so the server samples with exactly that key; without it the server draws from its
own sequence. A text frame from the server (a refused request or an inference error) raises
`RuntimeError` with the server's message, as openpi's client does; the server then closes the
connection, and the next call reconnects.
"""

from __future__ import annotations

import numpy as np
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from pointvla_jax.serve.msgpack_numpy import packb, unpackb
from pointvla_jax.serve.observation import REALTIME_KEY, RNG_KEY


def key_data(rng) -> np.ndarray:
    """A legacy `jax.random.PRNGKey` (uint32 (2,)) or a typed key → uint32 (2,) numpy key data."""
    if hasattr(rng, "dtype") and not np.issubdtype(rng.dtype, np.integer):  # a typed jax key
        import jax

        rng = jax.random.key_data(rng)
    data = np.asarray(rng)
    if data.shape != (2,) or data.dtype != np.uint32:
        raise ValueError(f"rng: expected a jax.random.PRNGKey (uint32 (2,)), got {data.dtype} {data.shape}")
    return data


def realtime_field(realtime) -> dict:
    """A `RealtimeChunking` (robot units) → the request's `realtime` map (`serve.observation`)."""
    return {"previous_actions": np.asarray(realtime.previous_actions, np.float32), "delay": int(realtime.delay),
            "execute_horizon": int(realtime.execute_horizon), "max_guidance": float(realtime.max_guidance),
            "schedule": str(realtime.schedule)}


class PolicyClient:
    """`metadata`, `use_points`, `seed`, `warmup`, `sample`, `sample_batch` over a websocket connection (see
    module docstring)."""

    def __init__(self, url: str, *, seed: int = 0, open_timeout: float = 30.0, timeout: float | None = 600.0):
        if not url.startswith(("ws://", "wss://")):
            raise ValueError(f"policy server address must start with ws:// or wss://, got {url!r}")
        self.url = url
        self.seed = seed  # as `Policy.seed`: the base of the keys an adapter derives (eval's VLAPolicy)
        self.last_reasoning = None  # the protocol's replies carry no reasoning tokens
        self.open_timeout = open_timeout
        self.timeout = timeout
        self._connection: ClientConnection | None = None
        self.metadata: dict = self._connect()

    def _connect(self) -> dict:
        self._connection = connect(self.url, compression=None, max_size=None, open_timeout=self.open_timeout,
                                   legacy=True)  # a long-lived connection, not a with-block
        return unpackb(self._receive())

    def _receive(self):
        message = self._connection.recv(timeout=self.timeout)
        if isinstance(message, str):
            self.close()
            raise RuntimeError(f"policy server {self.url}: {message}")
        return message

    def infer(self, observation: dict) -> dict:
        """Sends one observation, returns the server's reply dict."""
        if self._connection is None:
            self.metadata = self._connect()
        try:
            self._connection.send(packb(observation))
        except ConnectionClosed:  # e.g. closed by the server after an earlier refused request
            self.metadata = self._connect()
            self._connection.send(packb(observation))
        return unpackb(self._receive())

    @property
    def use_points(self) -> bool:
        return self.metadata.get("point_cloud") is not None

    def warmup(self, batch_size: int = 1) -> None:
        """Nothing to do: the server compiles before it listens."""

    @property
    def supports_realtime(self) -> bool:
        """Whether the server takes the `realtime` request field (its metadata says so)."""
        return bool(self.metadata.get("realtime_chunking"))

    def sample(self, observation: dict, rng=None, realtime=None) -> np.ndarray:
        """np.float32 (horizon, action_dim) in robot units for one observation; `realtime` (a
        `models.sampling.RealtimeChunking`, robot units) travels as the request's `realtime` field."""
        request = dict(observation)
        if rng is not None:
            request[RNG_KEY] = key_data(rng)
        if realtime is not None:
            request[REALTIME_KEY] = realtime_field(realtime)
            if not self.supports_realtime:
                raise ValueError(f"policy server {self.url} does not advertise real-time chunking "
                                 f"(metadata 'realtime_chunking'); sample without realtime")
        return np.asarray(self.infer(request)["actions"], np.float32)

    def sample_batch(self, observations: list[dict], rng=None) -> np.ndarray:
        """(B, horizon, action_dim): one request per observation; row i uses fold_in(rng, i) when rng is given
        (so it equals in-process `sample` with those keys, not an in-process `sample_batch`)."""
        keys = [None] * len(observations)
        if rng is not None:
            import jax

            keys = [jax.random.fold_in(rng, i) for i in range(len(observations))]
        return np.stack([self.sample(o, rng=k) for o, k in zip(observations, keys, strict=True)])

    def close(self) -> None:
        if self._connection is not None:
            self._connection.close()
            self._connection = None

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
