"""Random-init policies of a training config, without training (policy, parallel and serving tests, bench/serve.py)."""

from __future__ import annotations

import os

import jax
import numpy as np

from pointvla_jax.data import synthetic
from pointvla_jax.data.tokenizer import build_tiny_processor_dir
from pointvla_jax.policy import Policy
from pointvla_jax.policy.export import spec_from_config
from pointvla_jax.training.policy_setup import initial_policy, make_processor


def shallow_tiny_config():
    """configs/tiny.py with one LM layer and a 2-block expert (points into block 1), for tests that compile train
    steps: what they compare (layouts, accumulation, remat and attention options, freezing, LoRA) does not depend
    on depth, and a train step's compile time grows with the layers."""
    from configs.tiny import get_config

    config = get_config()
    config.model.vlm.text.num_hidden_layers = 1
    config.model.expert.depth, config.model.expert.inject_blocks = 2, (1,)
    return config


def random_policy(config, processor_dir: str, seed: int = 0):
    """(processor, model, float32 params) of `config` (a training ConfigDict) from scratch, with a tiny
    tokenizer trained on the synthetic task's texts into `processor_dir`."""
    build_tiny_processor_dir(processor_dir, [synthetic.INSTRUCTION, synthetic.REASONING],
                             vocab_size=int(config.processor.get("tiny_vocab_size", 512)))
    processor = make_processor(config, processor_dir)
    model, params = initial_policy(config, processor, jax.random.PRNGKey(seed))
    return processor, model, params


def write_random_export(config, directory: str, seed: int = 0, expert_noise: float = 0.0) -> str:
    """Random params of `config` (a training ConfigDict), a tiny tokenizer and unit statistics
    (state mean 0 / std 1, actions in [-1, 1]) saved with `Policy.save`; returns the export directory.
    `expert_noise` > 0 moves every expert leaf but the injector's by normal noise of that scale (conftest's
    `as_pretrained`): a fresh expert's adaLN-Zero blocks are the identity, so skipping one would change nothing."""
    processor_dir = os.path.join(directory + "_processor")
    _, model, params = random_policy(config, processor_dir, seed)
    if expert_noise:
        from conftest import as_pretrained

        params = dict(params, expert=as_pretrained(params["expert"], jax.random.PRNGKey(seed + 1), expert_noise))
    expert = model.config.expert
    unit = {"mean": np.zeros(expert.state_dim, np.float32), "std": np.ones(expert.state_dim, np.float32),
            "min": -np.ones(expert.state_dim, np.float32), "max": np.ones(expert.state_dim, np.float32)}
    statistics = {"normalization": {"state": "mean_std", "action": "min_max"},
                  "datasets": {"main": {"state": unit, "action": dict(unit)}}}
    policy = Policy(model, jax.tree_util.tree_map(np.asarray, params), statistics, processor_dir,
                    spec_from_config(config, bool(expert.inject_blocks)), reasoning=False)
    return policy.save(directory)


def synthetic_raw_batch(batch: int, horizon: int, reasoning, is_pad: np.ndarray, num_points: int = 64) -> dict:
    """A raw training batch (the pipeline's keys, before the processor) from `batch` synthetic episodes' first
    frames: `reasoning` (B,) strings, `is_pad` (B, horizon) bool, clouds of `num_points` all valid."""
    episodes = list(synthetic.synthetic_episodes(batch, steps=horizon, num_points=num_points, seed=1))
    return dict(images={cam: np.stack([e["images"][cam][0] for e in episodes]) for cam in synthetic.CAMERAS},
                language_instruction=np.array([synthetic.INSTRUCTION] * batch, object),
                reasoning=np.array(reasoning, object),
                state=np.stack([e["state"][0] for e in episodes]), actions=np.stack([e["action"] for e in episodes]),
                is_pad=is_pad, point_cloud=np.stack([e["point_cloud"][0] for e in episodes]),
                point_mask=np.ones((batch, num_points), bool))
