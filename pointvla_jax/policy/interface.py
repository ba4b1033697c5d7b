"""`BasePolicy`: what every policy of this project is, in process or over the network.

`pointvla_jax.policy.Policy` (an export loaded in this process) and `pointvla_jax.serve.PolicyClient`
(a policy server over openpi's websocket protocol) both follow it, so a robot loop, `eval.py` or the
closed-loop adapter (`eval.policy.VLAPolicy`) takes either:

    def run(policy: BasePolicy, observation: dict) -> np.ndarray:
        policy.warmup()
        return policy.sample(observation, rng=jax.random.PRNGKey(0))   # float32 (horizon, action_dim)

The observation is the dict `pointvla_jax.policy.observation` describes (state, images, prompt and, when
`use_points`, point_cloud / point_mask); `metadata` describes what it must hold (cameras with their sizes,
state_dim, action_dim, action_horizon, point_cloud), as the server's first frame does.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class BasePolicy(Protocol):
    """Observations in, action chunks in robot units out (see the module docstring).

    Attributes:
      metadata: {"cameras": {name: [H, W]}, "state_dim", "action_dim", "action_horizon", "point_cloud": None
        or {"point_dim", "num_points", "crop_low", "crop_high", ...}, ...}.
      use_points: whether observations carry a point cloud.
      seed: the base of the policy's own key stream (used when `rng` is None).
      last_reasoning: (N,) int32 reasoning tokens of the last call's first row, or None.
    """

    metadata: Mapping[str, Any]
    seed: int
    last_reasoning: np.ndarray | None

    @property
    def use_points(self) -> bool: ...

    def warmup(self, batch_size: int = 1) -> None:
        """Compiles (or connects) so that the first real call is as fast as the rest."""

    def sample(self, observation: Mapping, rng=None) -> np.ndarray:
        """float32 (horizon, action_dim) chunk for one observation; `rng` a jax PRNG key or None."""

    def sample_batch(self, observations: Sequence[Mapping], rng=None) -> np.ndarray:
        """float32 (B, horizon, action_dim) chunks, row b for observations[b]."""
