"""Sampling an action chunk from the ScaleDP expert in one compiled call.

DexVLA recomputes everything at every denoising step. Here what does not depend
on the noisy sample is computed once per chunk, before the loop, by the same
`ScaleDP.context` the training forward uses: the `combine` MLP and
`cond_obs_emb`, the point encoder, the timestep embeddings of the whole schedule,
and the adaLN modulations of every block for every step of the schedule, as one
(S·B, D) x (D, 6D) matmul per block instead of S matrix-vector products. The
loop itself (`diffusion.sample_loop`) is a `lax.scan` over `ScaleDP.denoise`.

The matmuls run on kernels in the inference layout (`inference_layout`: stored (out, in), about
twice as fast on CPU at the 50 rows of a batch-1 chunk, no slower at batch 8). Params made once
by `prepare_inference_params` (what the `Policy` does) are used as they are; plain params are
transposed inside the compiled call, once per chunk, before the loop.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from pointvla_jax.core.diffusion import DDIMScheduler, Scheduler, check_prediction_type, dexvla_scheduler, sample_loop
from pointvla_jax.models.inference_layout import (
    InferenceParams,
    flax_params,
    inference_layout_in_jit,
    prepare_inference_params,
)
from pointvla_jax.models.scaledp import DenoiseContext, ScaleDP, ScaleDPConfig, check_expert_arguments


def expert_scheduler(config: ScaleDPConfig) -> DDIMScheduler:
    """DexVLA's DDIM schedule with this expert's `num_train_timesteps`, reading its `prediction_type`."""
    return dexvla_scheduler(config.prediction_type, config.num_train_timesteps)


@functools.lru_cache(maxsize=32)
def chunk_sampler(config: ScaleDPConfig, scheduler: Scheduler, eta: float = 0.0):
    """A jitted `(params, rng, cond, state, points, points_mask, initial_noise) -> (B, T, A)` for this expert
    and schedule; `params` a plain tree or `InferenceParams`. Cached per (config, scheduler, eta), so every
    caller shares one compilation per input shape and params kind.
    """
    model = ScaleDP(config)

    def sample(params, rng, cond, state, points=None, points_mask=None, initial_noise=None):
        stored = inference_layout_in_jit(params)

        def apply(*args, **kwargs):  # the view at each use: inside the loop body for `denoise`
            return model.apply({"params": flax_params(stored)}, *args, **kwargs)

        noise_rng, step_rng = jax.random.split(rng)
        if initial_noise is None:
            initial_noise = jax.random.normal(noise_rng, (cond.shape[0], config.horizon, config.action_dim),
                                              jnp.float32)
        # (S, 1) timesteps broadcast against the (B,) rows: one context holds every step's modulations.
        timestep_schedule = jnp.asarray(scheduler.timesteps())[:, None]
        context = apply(timestep_schedule, cond, state, points, points_mask, method=ScaleDP.context)

        def denoise(x, t, step_index):
            del t  # the step's timestep is already folded into its modulations
            return apply(x, context.step(step_index), method=ScaleDP.denoise)

        return sample_loop(scheduler, denoise, initial_noise, rng=step_rng, eta=eta)

    return jax.jit(sample)


def sample_action_chunk(
    config: ScaleDPConfig,
    params: dict | InferenceParams,
    rng: jax.Array,
    cond: Float[Array, "B C"],
    state: Float[Array, "B S"],
    points: Float[Array, "B N P"] | None = None,
    points_mask: Bool[Array, "B N"] | None = None,
    scheduler: Scheduler | None = None,
    eta: float = 0.0,
    initial_noise: Float[Array, "B T A"] | None = None,
) -> Float[Array, "B T A"]:
    """Denoises a (B, horizon, action_dim) float32 chunk from Gaussian noise (or `initial_noise`).

    The default schedule is DexVLA's (DDIM over the expert's `num_train_timesteps`, 100 for DexVLA, 10 inference
    steps), reading the output as the expert's `prediction_type`; a given `scheduler` must read it the same way.
    Inputs are validated here, outside the compiled function, so bad shapes or NaN points raise a clear error
    rather than producing NaN actions. `params` are the expert's tree, or the same made once by
    `prepare_inference_params` (faster: no per-call transposes).
    """
    scheduler = scheduler or expert_scheduler(config)
    check_prediction_type(scheduler, config.prediction_type)
    batch = cond.shape[0]
    noise_shape = tuple(initial_noise.shape) if initial_noise is not None else (
        batch, config.horizon, config.action_dim)
    check_expert_arguments(config, jax.ShapeDtypeStruct(noise_shape, jnp.float32),
                           jax.ShapeDtypeStruct((batch,), jnp.int32), cond, state, points, points_mask)
    if eta and not isinstance(scheduler, DDIMScheduler):
        raise ValueError("eta applies to DDIM only")
    sampler = chunk_sampler(config, scheduler, float(eta))
    return sampler(params, rng, cond, state, points, points_mask, initial_noise)


__all__ = ["DenoiseContext", "InferenceParams", "chunk_sampler", "expert_scheduler", "prepare_inference_params",
           "sample_action_chunk"]
