"""How close are a policy's chunks to the demo on its own training frames, and how much do they vary with the noise?

    python experiments/sim/diagnostics/chunk_error.py EXPORT DATASET_DIR

Per episode: mean |chunk - demo chunk| at frames 0, 50, 100, 200, 300; then, at frame 100 of the first
episode, the per-dimension spread of the first chunk row over 4 noise seeds.
"""

import sys

import jax
import numpy as np
import tensorflow_datasets as tfds

from pointvla_jax.policy import Policy

FRAMES = (0, 50, 100, 200, 300)


def observation(policy: Policy, step) -> dict:
    obs = {"state": step["observation"]["state"].numpy(), "prompt": step["language_instruction"].numpy().decode()}
    if policy.metadata["cameras"]:
        obs["images"] = {c: step["observation"][f"image_{c}"].numpy() for c in policy.metadata["cameras"]}
    return obs


def main(export: str, dataset: str, episodes: int = 4) -> None:
    policy = Policy.load(export)
    horizon = policy.model.config.expert.horizon
    np.set_printoptions(precision=3, suppress=True, linewidth=160)
    for e, episode in enumerate(tfds.builder_from_directory(dataset).as_dataset(split="train").take(episodes)):
        steps = list(episode["steps"])
        actions = np.stack([s["action"].numpy() for s in steps])
        errors = []
        for t in FRAMES:
            demo = actions[t:t + horizon]
            chunk = policy.sample(observation(policy, steps[t]), jax.random.PRNGKey(t))[:len(demo)]
            errors.append(np.abs(chunk - demo).mean())
        print(f"episode {e}: mean |chunk - demo| at frames {FRAMES}: {np.round(errors, 4)}")
        if e == 0:
            obs = observation(policy, steps[100])
            rows = np.stack([policy.sample(obs, jax.random.PRNGKey(seed))[0] for seed in range(4)])
            print("frame 100, demo action      ", actions[100])
            print("frame 100, mean first row   ", rows.mean(0))
            print("frame 100, spread over seeds", rows.std(0))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
