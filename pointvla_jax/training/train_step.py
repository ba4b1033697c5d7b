"""The train step: frozen leaves behind stop_gradient, gradient accumulation, optimizer update, metrics.

One pure function `train_step(state, batch) -> (state, metrics)` serves every
parallel layout: `training/parallel.py` compiles it under jit over a (data,
fsdp) mesh or under pmap over local devices (gradients averaged across them).
The diffusion noise and timesteps of a step are drawn from
`fold_in(state.rng, step)` for the whole global batch, before the batch is
split (`diffusion_inputs`), so every layout trains on the same numbers.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from pointvla_jax.training.optimizer import stop_gradient_frozen

LossFn = Callable[[Any, dict], tuple[jax.Array, dict]]


class TrainState(NamedTuple):
    """step: int32 (); params, opt_state: pytrees; rng: uint32 (2,) base key (never split in place)."""

    step: jax.Array
    params: Any
    opt_state: Any
    rng: jax.Array


def init_train_state(params, optimizer: optax.GradientTransformation, seed: int) -> TrainState:
    return TrainState(jnp.zeros((), jnp.int32), params, optimizer.init(params), jax.random.PRNGKey(seed))


@functools.partial(jax.jit, static_argnums=(2, 3, 4, 5))
def diffusion_inputs(rng: jax.Array, step: jax.Array, batch_size: int, horizon: int, action_dim: int,
                     num_train_timesteps: int) -> dict[str, jax.Array]:
    """noise (B, T, A) f32 ~ N(0, 1) and timesteps (B,) int32 ~ U[0, num_train_timesteps), for one step."""
    noise_key, time_key = jax.random.split(jax.random.fold_in(rng, step))
    return dict(noise=jax.random.normal(noise_key, (batch_size, horizon, action_dim), jnp.float32),
                timesteps=jax.random.randint(time_key, (batch_size,), 0, num_train_timesteps, jnp.int32))


def _micro_batches(batch: dict, steps: int) -> dict:
    """(B, ...) → (steps, B / steps, ...), taking rows strided so each device keeps its own rows."""
    def split(x):
        if x.shape[0] % steps:
            raise ValueError(f"batch of {x.shape[0]} rows does not split into {steps} accumulation steps")
        return jnp.swapaxes(x.reshape(x.shape[0] // steps, steps, *x.shape[1:]), 0, 1)
    return jax.tree_util.tree_map(split, batch)


def make_train_step(loss_fn: LossFn, optimizer: optax.GradientTransformation, labels, learning_rate,
                    grad_accum_steps: int = 1, axis_name: str | None = None):
    """`train_step(state, batch) -> (state, metrics)`; `loss_fn(params, batch) -> (loss, metrics)`.

    Metrics (float32 scalars): the loss_fn's, `grad_norm` (global norm of the
    trainable gradients, before clipping) and `learning_rate`.
    """
    def gradients(params, batch):
        loss = lambda p: loss_fn(stop_gradient_frozen(p, labels), batch)
        (_, metrics), grads = jax.value_and_grad(loss, has_aux=True)(params)
        return grads, metrics

    def train_step(state: TrainState, batch: dict):
        if grad_accum_steps == 1:
            grads, metrics = gradients(state.params, batch)
        else:
            def accumulate(total, micro):
                grads, metrics = gradients(state.params, micro)
                return jax.tree_util.tree_map(jnp.add, total, (grads, metrics)), None

            micro = _micro_batches(batch, grad_accum_steps)
            zeros = jax.eval_shape(gradients, state.params, jax.tree_util.tree_map(lambda x: x[0], micro))
            zeros = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), zeros)
            (grads, metrics), _ = jax.lax.scan(accumulate, zeros, micro)
            grads, metrics = jax.tree_util.tree_map(lambda x: x / grad_accum_steps, (grads, metrics))
        if axis_name is not None:
            grads, metrics = jax.lax.pmean((grads, metrics), axis_name)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        lr = learning_rate(state.step) if callable(learning_rate) else learning_rate
        metrics = {**metrics, "grad_norm": optax.tree.norm(grads), "learning_rate": jnp.asarray(lr, jnp.float32)}
        return TrainState(state.step + 1, params, opt_state, state.rng), metrics

    return train_step


def make_eval_step(loss_fn: LossFn, axis_name: str | None = None):
    """`eval_step(params, batch) -> metrics`, the loss_fn's metrics without an update (averaged over devices)."""
    def eval_step(params, batch):
        metrics = loss_fn(params, batch)[1]
        return metrics if axis_name is None else jax.lax.pmean(metrics, axis_name)
    return eval_step
