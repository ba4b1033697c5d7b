"""The policy of an evaluation config, and the closed-loop adapter that feeds it simulator observations.

    policy = load_for_eval(config)                   # a `pointvla_jax.policy.Policy`
    policy = policy_for_eval(config)                 # the same, or a PolicyClient of eval.policy_server
    sim_policy = VLAPolicy(policy, camera_map(config))
    sim_policy.reset(episode_seed)
    chunk = sim_policy.act(observation)              # (T, 14) float32, raw (un-normalised) joint targets

No MuJoCo and no TensorFlow here: a simulator observation is read by its attributes only.
"""

from __future__ import annotations

import inspect
import os

import jax
import ml_collections
import numpy as np

from pointvla_jax.policy import BasePolicy, Policy


def load_for_eval(config: ml_collections.ConfigDict) -> Policy:
    """The policy of `config.checkpoint` with the eval keys' dataset, reasoning, seed and
    `sim.empty_point_cloud`. The config supplies the preprocessing only for an export that does not describe
    its own (written before policy.json)."""
    directory = config.checkpoint
    if not os.path.isdir(directory):
        raise ValueError(f"checkpoint directory {directory!r} does not exist")
    ev = config.eval
    return Policy.load(directory, dataset=ev.dataset, reasoning=ev.reasoning, seed=ev.seed, config=config,
                       max_new_tokens=ev.max_new_tokens or None, empty_point_cloud=ev.sim.empty_point_cloud)


def policy_for_eval(config: ml_collections.ConfigDict) -> BasePolicy:
    """`load_for_eval(config)`, or with `config.eval.policy_server` a `PolicyClient` of that server: the same
    interface, and the adapter's keys travel with each query, so a rollout repeats the in-process one."""
    ev = config.eval
    if not ev.policy_server:
        return load_for_eval(config)
    from pointvla_jax.serve.client import PolicyClient

    client = PolicyClient(ev.policy_server, seed=ev.seed)
    served = client.metadata
    if served.get("reasoning") is not None and bool(served["reasoning"]) != bool(ev.reasoning):
        client.close()
        raise ValueError(f"config.eval.reasoning is {bool(ev.reasoning)} but the server at {ev.policy_server} "
                         f"{'generates' if served['reasoning'] else 'skips'} reasoning: start it with "
                         f"--reasoning {str(bool(ev.reasoning)).lower()} or set config.eval.reasoning")
    if ev.dataset and served.get("dataset") not in (None, ev.dataset):
        client.close()
        raise ValueError(f"config.eval.dataset is {ev.dataset!r} but the server at {ev.policy_server} normalises "
                         f"with {served['dataset']!r}: start it with --dataset {ev.dataset}")
    return client


class VLAPolicy:
    """A `pointvla_jax.sim.rollout.EpisodePolicy` over a `BasePolicy` (a `Policy` or a `PolicyClient`):
    simulator observation → policy observation.

    `cameras` maps each policy camera to the simulator camera that renders it. The diffusion noise of
    query q of the episode with seed s is drawn from fold_in(fold_in(PRNGKey(policy.seed), s), q):
    rollouts repeat exactly.
    """

    def __init__(self, policy: BasePolicy, cameras: dict[str, str]):
        self.policy = policy
        self.cameras = dict(cameras)  # policy camera → observation camera
        missing = [c for c in policy.metadata["cameras"] if c not in self.cameras]
        if missing:
            raise ValueError(f"no observation camera for the policy's camera(s) {missing}")
        self._base_key = jax.random.PRNGKey(policy.seed)
        self._key = self._base_key
        self._queries = 0

    @property
    def last_reasoning(self) -> np.ndarray | None:
        return self.policy.last_reasoning

    def reset(self, seed: int) -> None:
        self._key = jax.random.fold_in(self._base_key, seed)
        self._queries = 0

    def observation(self, observation) -> dict:
        """A simulator observation as the policy's observation dict."""
        images = {}
        for camera, source in self.cameras.items():
            if source not in observation.images:
                raise ValueError(f"policy camera {camera!r} reads observation camera {source!r}, which the "
                                 f"observation lacks (it has {sorted(observation.images)})")
            images[camera] = np.asarray(observation.images[source])
        out = {"state": np.asarray(observation.state, np.float32), "images": images,
               "prompt": observation.instruction}
        if self.policy.use_points:
            if observation.point_cloud is None:
                raise ValueError("the policy injects point clouds but the observation has none "
                                 "(set config.eval.sim.point_cloud_cameras)")
            out["point_cloud"] = np.asarray(observation.point_cloud, np.float32)
            if observation.point_mask is not None:
                out["point_mask"] = np.asarray(observation.point_mask, bool)
        return out

    def act(self, observation, realtime=None) -> np.ndarray:
        """(T, 14) float32 raw joint-space chunk for `observation` (row 0 is for its step); `realtime` (a
        `RealtimeChunking` in robot units) guides it toward the previous chunk's remainder."""
        key = jax.random.fold_in(self._key, self._queries)
        self._queries += 1
        if realtime is None:
            return self.policy.sample(self.observation(observation), rng=key)
        if "realtime" not in inspect.signature(self.policy.sample).parameters:
            raise ValueError(f"execution 'rtc' needs a policy that samples with real-time chunking; "
                             f"{type(self.policy).__name__} does not")
        return self.policy.sample(self.observation(observation), rng=key, realtime=realtime)
