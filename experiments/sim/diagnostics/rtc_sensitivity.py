"""Can real-time chunking steer this expert? Its clean-chunk estimate's sensitivity to x_t, and the prefix it follows.

    python experiments/sim/diagnostics/rtc_sensitivity.py EXPORT

RTC's correction at each DDIM step is g = (∂x̂₀/∂x_t)ᵀ [W ⊙ (Y − x̂₀)] (docs/realtime_chunking.md), so it can
move the chunk only as far as the expert's estimate x̂₀ depends on x_t. An exact denoiser has ‖J v‖/‖v‖ → 1
as ᾱ → 1. Printed: (1) per DDIM step, ‖J v‖/‖v‖ for random unit directions v (a `jax.jvp` through the
expert at x_t = √ᾱ·x₀ + √(1−ᾱ)·ε, x₀ the expert's own chunk), averaged over 3 (ε, v); (2) on 3 example
observations (random images), the guided chunk against a previous chunk's remainder Y (d = 10, s = 25):
the mean over the first d rows of max |a − y| over the action dims, and the seam |a_d − y_(d−1)|, for no
guidance and β = 10, 100, 10⁴ (robot units).
"""

import dataclasses
import sys

import jax
import jax.numpy as jnp
import numpy as np

from pointvla_jax.core.diffusion import dexvla_scheduler
from pointvla_jax.models.pointvla import fused_condition
from pointvla_jax.models.sampling import RealtimeChunking, _denoiser, sample_action_chunk
from pointvla_jax.policy import Policy

DELAY, EXECUTE = 10, 25


def sensitivity(policy: Policy) -> None:
    config = policy.model.config.expert
    scheduler = dexvla_scheduler(config.prediction_type)
    unclipped = dataclasses.replace(scheduler, clip_sample=False)
    key = jax.random.PRNGKey(0)
    batch = policy.model_inputs([policy.example_observation(seed=0, prompt="transfer the cube")], key)
    cond, _, _ = fused_condition(
        policy.model, policy.inference_params, batch, reasoning=False, max_new_tokens=policy.max_new_tokens
    )
    params = policy.inference_params["expert"]
    x0 = sample_action_chunk(config, params, key, cond, batch["state"])  # network units
    timesteps = scheduler.timesteps()

    @jax.jit
    def jv_norm(eps, v, index):
        denoise, _, _ = _denoiser(config, scheduler, params, key, cond, batch["state"], None, None, eps)
        t = jnp.asarray(timesteps)[index]
        alpha = scheduler.alpha_prod(t)
        x_t = alpha**0.5 * x0 + (1 - alpha) ** 0.5 * eps
        _, jv = jax.jvp(lambda x: unclipped.estimates(denoise(x, t, index), t, x)[0], (x_t,), (v,))
        return jnp.linalg.norm(jv) / jnp.linalg.norm(v), alpha

    rng = np.random.default_rng(0)
    for index in range(len(timesteps)):
        norms = []
        for _ in range(3):
            eps, v = (jnp.asarray(rng.normal(size=x0.shape), jnp.float32) for _ in range(2))
            norm, alpha = jv_norm(eps, v, index)
            norms.append(float(norm))
        print(
            f"step {index} t={int(timesteps[index])} alpha_bar={float(alpha):.4f} ||J v||/||v|| = {np.mean(norms):.4f}",
            flush=True,
        )


def prefix(policy: Policy) -> None:
    for seed in range(3):
        obs = policy.example_observation(seed=seed, prompt="transfer the cube")
        previous = np.asarray(policy.sample(obs, rng=jax.random.PRNGKey(100 + seed)))[5:]
        chunks = {"no guidance": np.asarray(policy.sample(obs, rng=jax.random.PRNGKey(seed)))}
        for beta in (10.0, 100.0, 1e4):
            guidance = RealtimeChunking(previous, DELAY, EXECUTE, beta, "exp")
            chunks[f"beta {beta:g}"] = np.asarray(policy.sample(obs, rng=jax.random.PRNGKey(seed), realtime=guidance))
        for name, chunk in chunks.items():
            error = np.abs(chunk[:DELAY] - previous[:DELAY]).max(axis=1).mean()
            seam = np.linalg.norm(chunk[DELAY] - previous[DELAY - 1])
            print(f"observation {seed}, {name}: prefix error {error:.4f}, seam {seam:.4f}", flush=True)


if __name__ == "__main__":
    loaded = Policy.load(sys.argv[1], reasoning=False)
    sensitivity(loaded)
    prefix(loaded)
