"""An exported checkpoint as something to evaluate: the model, its processor and statistics, and the
closed-loop `Policy` adapter over simulator observations.

    loaded = load_for_eval(config)                    # config: a training config with the eval keys
    policy = VLAPolicy(loaded, camera_map(config), dataset="main", reasoning=False, seed=0)
    policy.reset(episode_seed)
    chunk = policy.act(observation)                   # (T, 14) float32, raw (un-normalised) joint targets

No MuJoCo and no TensorFlow here: an observation is read by its attributes only.
"""

from __future__ import annotations

import dataclasses
import os

import jax
import ml_collections
import numpy as np

from pointvla_jax.data.normalization import normalization_methods, normalize, unnormalize
from pointvla_jax.data.processor import VLAProcessor
from pointvla_jax.models.pointvla import PointVLA, sample_actions
from pointvla_jax.training.batches import flatten_images, policy_batch
from pointvla_jax.training.export import load_exported_policy
from pointvla_jax.training.policy_setup import make_processor


@dataclasses.dataclass(frozen=True)
class LoadedPolicy:
    """An export ready for inference.

    Attributes:
      model: the PointVLA module (`model.config.expert` is the ScaleDP config).
      params: float32 param tree {"vlm", "fusion", "expert"}.
      statistics: the export's dataset statistics ({"normalization", "datasets": {name: {...}}}).
      processor: the processor of the training config, over the export's tokenizer files.
    """

    model: PointVLA
    params: dict
    statistics: dict
    processor: VLAProcessor

    @property
    def use_points(self) -> bool:
        return bool(self.model.config.expert.inject_blocks)

    def with_expert(self, **changes) -> "LoadedPolicy":
        """The same policy with its expert config changed (e.g. skip_blocks); same params (minus a dropped
        injector when inject_blocks becomes empty)."""
        cfg = self.model.config
        expert = dataclasses.replace(cfg.expert, **changes)
        params = self.params
        if not expert.inject_blocks and "injector" in params["expert"]:
            params = dict(params, expert={k: v for k, v in params["expert"].items() if k != "injector"})
        return dataclasses.replace(self, model=PointVLA(dataclasses.replace(cfg, expert=expert)), params=params)

    def dataset_statistics(self, name: str = "") -> dict:
        """{"state": {...}, "action": {...}} of dataset `name` ("" = the only one)."""
        datasets = self.statistics["datasets"]
        if not name:
            if len(datasets) != 1:
                raise ValueError(f"the export has statistics of several datasets {sorted(datasets)}; "
                                 f"choose one with --config.eval.dataset")
            name = next(iter(datasets))
        if name not in datasets:
            raise ValueError(f"config.eval.dataset: no statistics for {name!r}; the export has {sorted(datasets)}")
        return datasets[name]


def load_for_eval(config: ml_collections.ConfigDict) -> LoadedPolicy:
    """Loads `config.checkpoint` (an export) with the processor the config trained it with."""
    directory = config.checkpoint
    if not os.path.isdir(directory):
        raise ValueError(f"checkpoint directory {directory!r} does not exist")
    model, params, statistics, processor_dir = load_exported_policy(directory)
    return LoadedPolicy(model, params, statistics, make_processor(config, processor_dir))


class VLAPolicy:
    """A `pointvla_jax.sim.rollout.Policy` over an exported PointVLA.

    Each `act` turns one observation into a one-row policy batch (processor prompt and pixels,
    the state normalised with the training statistics, the point cloud and its mask), samples a
    chunk with `sample_actions` and un-normalises it. `sample_actions`' pieces are jitted and
    cached per model config, and the processor pads to `max_length`, so every call after the
    first reuses one compilation. The diffusion noise of query q of the episode with seed s is
    drawn from fold_in(fold_in(PRNGKey(seed), s), q): rollouts repeat exactly.
    """

    def __init__(self, loaded: LoadedPolicy, cameras: dict[str, str], *, dataset: str = "", reasoning: bool = True,
                 max_new_tokens: int = 0, seed: int = 0):
        self.loaded = loaded
        self.cameras = dict(cameras)  # policy camera → observation camera
        missing = [c for c in loaded.processor.cameras if c not in self.cameras]
        if missing:
            raise ValueError(f"no observation camera for the policy's camera(s) {missing}")
        self.stats = loaded.dataset_statistics(dataset)
        self.methods = normalization_methods(loaded.statistics["normalization"])
        self.reasoning = reasoning
        self.max_new_tokens = max_new_tokens or None
        self._base_key = jax.random.PRNGKey(seed)
        self._key = self._base_key
        self._queries = 0
        self.last_reasoning = None  # (N,) int32 token ids of the last query's reasoning, if generated

    def reset(self, seed: int) -> None:
        self._key = jax.random.fold_in(self._base_key, seed)
        self._queries = 0

    def batch(self, observation) -> dict[str, np.ndarray]:
        """One observation → the one-row policy batch (`training.batches.policy_batch` layout)."""
        images = {}
        for camera, source in self.cameras.items():
            if source not in observation.images:
                raise ValueError(f"policy camera {camera!r} reads observation camera {source!r}, which the "
                                 f"observation lacks (it has {sorted(observation.images)})")
            images[camera] = np.asarray(observation.images[source])[None]
        state = normalize(np.asarray(observation.state, np.float32), self.stats["state"], self.methods["state"])
        raw = {"images": images, "language_instruction": [observation.instruction],
               "state": np.asarray(state, np.float32)[None]}
        if self.loaded.use_points:
            if observation.point_cloud is None:
                raise ValueError("the policy injects point clouds but the observation has none "
                                 "(set config.eval.sim.point_cloud_cameras)")
            raw["point_cloud"] = np.asarray(observation.point_cloud, np.float32)[None]
            raw["point_mask"] = np.asarray(observation.point_mask, bool)[None]
        return policy_batch(raw, self.loaded.processor, train=False, use_points=self.loaded.use_points)

    def act(self, observation) -> np.ndarray:
        """(T, 14) float32 raw joint-space chunk for `observation` (row 0 is for its step)."""
        key = jax.random.fold_in(self._key, self._queries)
        self._queries += 1
        out = sample_actions(self.loaded.model, self.loaded.params, key, flatten_images(self.batch(observation)),
                             reasoning=self.reasoning, max_new_tokens=self.max_new_tokens)
        if out.reasoning is not None:
            self.last_reasoning = np.asarray(out.reasoning[0, :int(out.num_reasoning_tokens[0])])
        actions = np.asarray(out.actions[0], np.float32)
        return np.asarray(unnormalize(actions, self.stats["action"], self.methods["action"]), np.float32)
