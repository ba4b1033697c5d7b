"""Does a policy read its camera, or its point cloud? Chunks on training frames with their own input and
with another episode's.

    python experiments/sim/diagnostics/observation_swap.py EXPORT DATASET_DIR [SWAP] [FRAME]

For each of 6 episodes, the chunk at FRAME (default 30) is sampled twice with the same state, prompt and
noise: once with the frame's own input, once with the input SWAP names: `image` (default) or
`point_cloud`, the next episode's at the same frame; `uniform_point_cloud`, as many points drawn
uniformly in the policy's crop box (far from any real scene). Prints the mean |chunk - demo chunk| of
each, their mean difference, and the difference between the two demos' chunks (how much reading the
input could change). A policy that ignores the input has |own - swapped| ~ 0.
"""

import sys

import jax
import numpy as np
import tensorflow_datasets as tfds

from pointvla_jax.policy import Policy

SWAPPABLE = ("image", "point_cloud", "uniform_point_cloud")


def main(export: str, dataset: str, swap: str = "image", frame: int = 30, episodes: int = 6) -> None:
    if swap not in SWAPPABLE:
        raise ValueError(f"what to swap: {swap!r}; one of {SWAPPABLE}")
    policy = Policy.load(export)
    if swap.endswith("point_cloud") and not policy.use_points:
        raise ValueError(f"{export}: this policy reads no point cloud; swap its image instead")
    camera = next(iter(policy.metadata["cameras"]))
    steps = [list(ep["steps"]) for ep in tfds.builder_from_directory(dataset).as_dataset(split="train").take(episodes)]
    horizon = policy.model.config.expert.horizon
    crop = policy.spec.point_cloud
    uniform = np.random.default_rng(0)

    def observation(e: int, swapped_from: int) -> dict:
        own, other = steps[e][frame]["observation"], steps[swapped_from][frame]["observation"]
        image = (other if swap == "image" else own)[f"image_{camera}"].numpy()
        result = {"state": own["state"].numpy(), "prompt": steps[e][frame]["language_instruction"].numpy().decode(),
                  "images": {camera: image}}
        if policy.use_points:
            result["point_cloud"] = (other if swap == "point_cloud" else own)["point_cloud"].numpy()
            if swap == "uniform_point_cloud" and swapped_from != e:
                result["point_cloud"] = uniform.uniform(crop.crop_low, crop.crop_high,
                                                        result["point_cloud"].shape).astype(np.float32)
        return result

    def demo(e: int) -> np.ndarray:
        return np.stack([steps[e][min(frame + i, len(steps[e]) - 1)]["action"].numpy() for i in range(horizon)])

    changes = []
    for e in range(episodes):
        other = (e + 1) % episodes
        own = policy.sample(observation(e, e), jax.random.PRNGKey(0))
        swapped = policy.sample(observation(e, other), jax.random.PRNGKey(0))
        changes.append(np.abs(own - swapped).mean())
        print(f"episode {e}: own {np.abs(own - demo(e)).mean():.4f}  swapped {swap} "
              f"{np.abs(swapped - demo(e)).mean():.4f}  |own - swapped| {changes[-1]:.4f}  "
              f"|demo - other demo| {np.abs(demo(e) - demo(other)).mean():.4f}")
    print(f"mean |own - swapped {swap}| {np.mean(changes):.4f}")


if __name__ == "__main__":
    arguments = sys.argv[1:]
    main(arguments[0], arguments[1], *arguments[2:3], *(int(a) for a in arguments[3:4]))
