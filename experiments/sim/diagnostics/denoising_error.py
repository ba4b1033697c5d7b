"""Where does a policy's chunk error come from: the denoiser at each noise level, or the sampler?

    python experiments/sim/diagnostics/denoising_error.py EXPORT DATASET_DIR

On frames 0, 50, 100, 200, 300 of the first 4 training episodes (normalised actions, [-1, 1]):
  * per training timestep t, the error of the clean chunk the expert implies in one step from
    x_t = add_noise(demo chunk, ε, t), clipped as DDIM clips it: small t is almost the answer given, t near
    the top of the schedule is the condition (instruction, images, state) alone;
  * the same at t = 90, 70, 50 with every frame's state replaced by another frame's (is the state read?);
  * the error of the sampled chunk (DDIM with 10 and 100 steps) and its spread over 4 noise seeds.
A sampled chunk no better than the one-step estimate at the first DDIM timestep (90) means the sampler
cannot repair what the condition alone got wrong: the denoiser's high-noise steps are the limit.
"""

import sys

import jax
import jax.numpy as jnp
import numpy as np
import tensorflow_datasets as tfds

from pointvla_jax.action_sampling import sample_action_chunk
from pointvla_jax.core.diffusion import dexvla_scheduler
from pointvla_jax.data.normalization import normalize
from pointvla_jax.models.pointvla import fused_condition
from pointvla_jax.models.scaledp import ScaleDP
from pointvla_jax.policy import Policy

FRAMES = (0, 50, 100, 200, 300)


def training_frames(policy: Policy, dataset: str, episodes: int = 4) -> tuple[list[dict], np.ndarray]:
    horizon = policy.model.config.expert.horizon
    observations, chunks = [], []
    for episode in tfds.builder_from_directory(dataset).as_dataset(split="train").take(episodes):
        steps = list(episode["steps"])
        actions = np.stack([s["action"].numpy() for s in steps])
        for t in FRAMES:
            step = steps[t]
            observation = {"state": step["observation"]["state"].numpy(),
                           "prompt": step["language_instruction"].numpy().decode()}
            if policy.metadata["cameras"]:
                observation["images"] = {c: step["observation"][f"image_{c}"].numpy()
                                         for c in policy.metadata["cameras"]}
            observations.append(observation)
            chunks.append(actions[t:t + horizon])  # frames <= 300 of 400: full chunks
    normalized = [normalize(c, policy._action_stats, policy._methods["action"]) for c in chunks]
    return observations, np.stack(normalized).astype(np.float32)


def main(export: str, dataset: str) -> None:
    policy = Policy.load(export)
    config = policy.model.config.expert
    scheduler = dexvla_scheduler(config.prediction_type)
    observations, demo = training_frames(policy, dataset)
    batch = policy.model_inputs(observations, jax.random.PRNGKey(0))
    cond, _, _ = fused_condition(policy.model, policy.params, batch, reasoning=False)
    expert = jax.jit(lambda x, t, state: ScaleDP(config).apply({"params": policy.params["expert"]}, x, t, cond, state))
    alphas = scheduler.alphas_cumprod
    rng = np.random.default_rng(0)

    def one_step_error(t: int, state) -> float:
        noise = rng.standard_normal(demo.shape).astype(np.float32)
        noisy = scheduler.add_noise(jnp.asarray(demo), jnp.asarray(noise), jnp.full((len(demo),), t, jnp.int32))
        output = expert(noisy, jnp.full((len(demo),), t, jnp.int32), state)
        original, _ = scheduler._predict_original(output, noisy, jnp.float32(alphas[t]))
        return float(jnp.abs(original - demo).mean())

    print(f"{export}: prediction_type {config.prediction_type}; {len(demo)} frames; mean |demo chunk - batch-mean "
          f"chunk| {np.abs(demo - demo.mean(0)).mean():.4f}")
    for t in (0, 5, 10, 20, 40, 60, 80, 90, 99):
        print(f"  t={t:3d}: one-step clean-chunk error {one_step_error(t, batch['state']):.4f}")
    rolled = jnp.roll(batch["state"], 1, axis=0)
    for t in (90, 70, 50):
        print(f"  t={t:3d}: with another frame's state {one_step_error(t, rolled):.4f}")
    for steps in (10, 100):
        chunks = np.stack([np.asarray(sample_action_chunk(config, policy.params["expert"], jax.random.PRNGKey(seed),
                                                          cond, batch["state"],
                                                          scheduler=scheduler.with_inference_steps(steps)))
                           for seed in range(4)])
        print(f"  DDIM {steps:3d} steps: chunk error {np.abs(chunks - demo).mean():.4f}, first-row spread over "
              f"seeds {chunks[:, :, 0].std(0).mean():.4f}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
