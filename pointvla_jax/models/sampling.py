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

import dataclasses
import functools

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from pointvla_jax.core.diffusion import (
    PREFIX_SCHEDULES,
    DDIMScheduler,
    Scheduler,
    check_prediction_type,
    dexvla_scheduler,
    prefix_weights,
    realtime_chunking_loop,
    sample_loop,
)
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


def _denoiser(config: ScaleDPConfig, scheduler: Scheduler, params, rng, cond, state, points, points_mask,
              initial_noise):
    """(denoise(x, t, i) -> model output, the initial noise (B, T, A), the loop's rng), traced inside a sampler:
    the per-chunk context (condition, points, every step's modulations) is computed here, once."""
    model = ScaleDP(config)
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

    return denoise, initial_noise, step_rng


@functools.lru_cache(maxsize=32)
def chunk_sampler(config: ScaleDPConfig, scheduler: Scheduler, eta: float = 0.0):
    """A jitted `(params, rng, cond, state, points, points_mask, initial_noise) -> (B, T, A)` for this expert
    and schedule; `params` a plain tree or `InferenceParams`. Cached per (config, scheduler, eta), so every
    caller shares one compilation per input shape and params kind.
    """
    def sample(params, rng, cond, state, points=None, points_mask=None, initial_noise=None):
        denoise, initial_noise, step_rng = _denoiser(config, scheduler, params, rng, cond, state, points,
                                                     points_mask, initial_noise)
        return sample_loop(scheduler, denoise, initial_noise, rng=step_rng, eta=eta)

    return jax.jit(sample)


@dataclasses.dataclass(frozen=True)
class RealtimeChunking:
    """Real-time chunking's guidance of one chunk (Black et al. 2025): agree with the previous chunk.

    Attributes:
      previous_actions: (B, T', A) or (T', A) float: the previous chunk's actions not yet executed when the
        new observation was taken, row 0 at the observation's step, T' ≥ horizon − execute_horizon rows
        (shorter ones are padded with their last row, which has weight 0). Network units in
        `sample_action_chunk`, robot units in `Policy.sample`.
      delay: d, control steps until the new chunk arrives (its first d actions are executed from the
        previous chunk): 0 ≤ d ≤ execute_horizon.
      execute_horizon: s, actions executed per chunk; the last s rows of the new chunk are free.
      max_guidance: β, the clip of the guidance weight (`core.diffusion.guidance_weight`).
      schedule: "exp" (the paper's default) or "linear" prefix weights.
    """

    previous_actions: object
    delay: int
    execute_horizon: int
    max_guidance: float = 10.0
    schedule: str = "exp"

    def checked(self, horizon: int, action_dim: int, batch: int | None = None) -> "RealtimeChunking":
        """This guidance with previous_actions as a (B, horizon, action_dim) float32 numpy-or-jax array;
        raises ValueError naming the bad field."""
        if self.schedule not in PREFIX_SCHEDULES:
            raise ValueError(f"RealtimeChunking.schedule: expected one of {PREFIX_SCHEDULES}, got {self.schedule!r}")
        if not 0 < self.execute_horizon <= horizon:
            rows = jnp.shape(self.previous_actions)[-2] if jnp.ndim(self.previous_actions) >= 2 else None
            if rows is not None and rows >= horizon and self.execute_horizon == horizon - rows:
                # A caller (the policy server) that derives execute_horizon as horizon - T' when none is given.
                raise ValueError(f"RealtimeChunking.previous_actions: {rows} rows, the whole action horizon "
                                 f"{horizon}, leave execute_horizon = horizon - rows = {self.execute_horizon} "
                                 f"actions to execute: pass only the previous chunk's actions not yet executed "
                                 f"(fewer than {horizon} rows), or give execute_horizon (1..{horizon})")
            raise ValueError(f"RealtimeChunking.execute_horizon: expected 1..{horizon}, got {self.execute_horizon}")
        if not 0 <= self.delay <= self.execute_horizon:
            raise ValueError(f"RealtimeChunking.delay: expected 0..execute_horizon={self.execute_horizon}, "
                             f"got {self.delay}")
        if not self.max_guidance >= 0:
            raise ValueError(f"RealtimeChunking.max_guidance: expected >= 0, got {self.max_guidance}")
        previous = jnp.asarray(self.previous_actions, jnp.float32)
        if previous.ndim == 2:
            previous = previous[None]
        needed = horizon - self.execute_horizon
        if previous.ndim != 3 or previous.shape[2] != action_dim or not needed <= previous.shape[1] <= horizon \
                or (batch is not None and previous.shape[0] != batch):
            raise ValueError(f"RealtimeChunking.previous_actions: expected ({batch or 'B'}, T', {action_dim}) with "
                             f"{needed} <= T' <= {horizon} (the overlap horizon - execute_horizon), got "
                             f"{tuple(jnp.shape(self.previous_actions))}")
        if not bool(jnp.all(jnp.isfinite(previous))):
            raise ValueError("RealtimeChunking.previous_actions: NaN or inf values")
        if previous.shape[1] == 0:
            previous = jnp.zeros((previous.shape[0], horizon, action_dim), jnp.float32)
        elif previous.shape[1] < horizon:
            pad = jnp.repeat(previous[:, -1:], horizon - previous.shape[1], axis=1)
            previous = jnp.concatenate([previous, pad], axis=1)
        return dataclasses.replace(self, previous_actions=previous)


@functools.lru_cache(maxsize=32)
def realtime_chunk_sampler(config: ScaleDPConfig, scheduler: DDIMScheduler, eta: float = 0.0, schedule: str = "exp"):
    """A jitted `(params, rng, cond, state, points, points_mask, initial_noise, previous, delay, execute_horizon,
    max_guidance) -> (B, T, A)`: `chunk_sampler` with real-time chunking's guidance toward `previous`
    (B, T, A) (`core.diffusion.realtime_chunking_loop`). delay, execute_horizon (int32 scalars) and
    max_guidance (float32) are traced: one compilation per input shape serves every delay.
    """
    def sample(params, rng, cond, state, points, points_mask, initial_noise, previous, delay, execute_horizon,
               max_guidance):
        denoise, initial_noise, step_rng = _denoiser(config, scheduler, params, rng, cond, state, points,
                                                     points_mask, initial_noise)
        weights = prefix_weights(config.horizon, delay, execute_horizon, schedule)
        return realtime_chunking_loop(scheduler, denoise, initial_noise, previous, weights, max_guidance,
                                      rng=step_rng, eta=eta)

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
    realtime: RealtimeChunking | None = None,
) -> Float[Array, "B T A"]:
    """Denoises a (B, horizon, action_dim) float32 chunk from Gaussian noise (or `initial_noise`).

    The default schedule is DexVLA's (DDIM over the expert's `num_train_timesteps`, 100 for DexVLA, 10 inference
    steps), reading the output as the expert's `prediction_type`; a given `scheduler` must read it the same way.
    Inputs are validated here, outside the compiled function, so bad shapes or NaN points raise a clear error
    rather than producing NaN actions. `params` are the expert's tree, or the same made once by
    `prepare_inference_params` (faster: no per-call transposes). `realtime` (previous actions in network
    units) guides the chunk to continue the previous one (`RealtimeChunking`); None samples as before.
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
    if realtime is None:
        sampler = chunk_sampler(config, scheduler, float(eta))
        return sampler(params, rng, cond, state, points, points_mask, initial_noise)
    if not isinstance(scheduler, DDIMScheduler):
        raise ValueError("real-time chunking guides DDIM only")
    realtime = realtime.checked(config.horizon, config.action_dim, batch)
    sampler = realtime_chunk_sampler(config, scheduler, float(eta), realtime.schedule)
    return sampler(params, rng, cond, state, points, points_mask, initial_noise, realtime.previous_actions,
                   jnp.int32(realtime.delay), jnp.int32(realtime.execute_horizon), jnp.float32(realtime.max_guidance))


__all__ = ["DenoiseContext", "InferenceParams", "RealtimeChunking", "chunk_sampler", "expert_scheduler",
           "prepare_inference_params", "realtime_chunk_sampler", "sample_action_chunk"]
