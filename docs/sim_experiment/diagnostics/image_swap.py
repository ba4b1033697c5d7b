"""Does a 2D policy read its camera? Chunks on training frames with their own image and with another episode's.

    python docs/sim_experiment/diagnostics/image_swap.py EXPORT DATASET_DIR [FRAME]

Prints, per episode, the mean |chunk - demo chunk| with the own image and with the next episode's image
(same state, prompt and noise), their mean difference, and the difference between the two demos' chunks
(what reading the image could change). A policy that ignores its camera has |own - swapped| ~ 0.
"""

import sys

import jax
import numpy as np
import tensorflow_datasets as tfds

from pointvla_jax.policy import Policy


def main(export: str, dataset: str, frame: int = 30, episodes: int = 6) -> None:
    policy = Policy.load(export)
    camera = next(iter(policy.metadata["cameras"]))
    steps = [list(ep["steps"]) for ep in tfds.builder_from_directory(dataset).as_dataset(split="train").take(episodes)]
    horizon = policy.model.config.expert.horizon

    def observation(e: int, image_from: int) -> dict:
        step = steps[e][frame]
        return {"state": step["observation"]["state"].numpy(), "prompt": step["language_instruction"].numpy().decode(),
                "images": {camera: steps[image_from][frame]["observation"][f"image_{camera}"].numpy()}}

    def demo(e: int) -> np.ndarray:
        return np.stack([steps[e][min(frame + i, len(steps[e]) - 1)]["action"].numpy() for i in range(horizon)])

    changes = []
    for e in range(episodes):
        other = (e + 1) % episodes
        own = policy.sample(observation(e, e), jax.random.PRNGKey(0))
        swapped = policy.sample(observation(e, other), jax.random.PRNGKey(0))
        changes.append(np.abs(own - swapped).mean())
        print(f"episode {e}: own {np.abs(own - demo(e)).mean():.4f}  swapped {np.abs(swapped - demo(e)).mean():.4f}  "
              f"|own - swapped| {changes[-1]:.4f}  |demo - other demo| {np.abs(demo(e) - demo(other)).mean():.4f}")
    print(f"mean |own - swapped| {np.mean(changes):.4f}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], *(int(a) for a in sys.argv[3:4]))
