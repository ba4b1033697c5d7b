"""The train step: frozen leaves behind stop_gradient, gradient accumulation, optimizer update, metrics.

One pure function `train_step(state, batch) -> (state, metrics)` serves every
parallel layout: `training/parallel.py` compiles it under jit over a (data,
fsdp) mesh or under pmap over local devices.

Global means. The loss function returns (sum, count) terms (`losses.LossTerm`).
The step first adds the counts over the whole global batch (a jit step sees the
global batch; under pmap a `psum` adds the devices'), then differentiates
Σ weight · sum / global count on each device and accumulation micro-batch and
adds those gradients (summed over micro-batches, `psum` over pmap devices). The
loss and its gradient are therefore the means over all labelled tokens of the
global batch, whatever the split; the counts depend on the batch only, so the
forward pass of the count evaluation is dead code that XLA drops.

Randomness. Row r of the global batch (rows numbered as the processes and
devices hold them) gets the key `fold_in(fold_in(state.rng, state.step), r)`;
the loss function draws that row's diffusion noise and timestep from it, inside
the compiled step. Every layout and process count thus trains on the same
numbers, and nothing is drawn on or copied to the host.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from pointvla_jax.core.losses import LossTerm, term_mean
from pointvla_jax.training.optimizer import stop_gradient_frozen

# loss_fn(params, batch, row_keys) -> {name: LossTerm}; row_keys (B, 2) uint32, one key per row of `batch`.
LossFn = Callable[[Any, dict, jax.Array], dict[str, LossTerm]]


class TrainState(NamedTuple):
    """step: int32 (); params, opt_state: pytrees; rng: uint32 (2,) base key (never split in place)."""

    step: jax.Array
    params: Any
    opt_state: Any
    rng: jax.Array


def init_train_state(params, optimizer: optax.GradientTransformation, seed: int) -> TrainState:
    return TrainState(jnp.zeros((), jnp.int32), params, optimizer.init(params), jax.random.PRNGKey(seed))


def row_keys(batch_key: jax.Array, num_rows: int, axis_name: str | None = None) -> jax.Array:
    """(num_rows, 2) uint32: the key of each row this program holds, `fold_in(batch_key, global row index)`.

    Under jit the program holds the whole global batch (rows 0..B-1); under pmap device i holds rows
    i·num_rows .. (i+1)·num_rows - 1 (`parallel.split_for_pmap` splits contiguously).
    """
    first = 0 if axis_name is None else jax.lax.axis_index(axis_name) * num_rows
    return jax.vmap(jax.random.fold_in, (None, 0))(batch_key, first + jnp.arange(num_rows))


def _micro_batches(tree, steps: int):
    """(B, ...) → (steps, B / steps, ...), taking rows strided so each device keeps its own rows."""
    def split(x):
        if x.shape[0] % steps:
            raise ValueError(f"batch of {x.shape[0]} rows does not split into {steps} accumulation steps")
        return jnp.swapaxes(x.reshape(x.shape[0] // steps, steps, *x.shape[1:]), 0, 1)
    return jax.tree_util.tree_map(split, tree)


def _rows(batch: dict) -> int:
    return jax.tree_util.tree_leaves(batch)[0].shape[0]


def _global_counts(loss_fn: LossFn, params, batch: dict, keys: jax.Array, axis_name: str | None):
    """({name: count over the global batch}, {name: weight}); only the counts of the terms are computed."""
    terms = loss_fn(params, batch, keys)
    counts = {name: term.count for name, term in terms.items()}
    if axis_name is not None:
        counts = jax.lax.psum(counts, axis_name)
    return counts, {name: term.weight for name, term in terms.items()}


def _metrics(totals: dict, counts: dict, weights: dict) -> dict:
    means = {name: term_mean(totals[name], counts[name]) for name in totals}
    return {"loss": sum(weights[name] * means[name] for name in means), **means}


def make_train_step(loss_fn: LossFn, optimizer: optax.GradientTransformation, labels, learning_rate,
                    grad_accum_steps: int = 1, axis_name: str | None = None):
    """`train_step(state, batch) -> (state, metrics)` with the objective of `loss_fn`'s terms over the global batch.

    Metrics (float32 scalars): `loss` (Σ weight · term mean), each term's mean, `grad_norm`
    (global norm of the trainable gradients, before clipping) and `learning_rate`.
    """
    def gradients(params, batch, keys, counts):
        def objective(p):
            terms = loss_fn(stop_gradient_frozen(p, labels), batch, keys)
            loss = sum(term.weight * term.total / jnp.maximum(counts[name], 1.0) for name, term in terms.items())
            return loss, {name: term.total for name, term in terms.items()}

        (_, totals), grads = jax.value_and_grad(objective, has_aux=True)(params)
        return grads, totals

    def train_step(state: TrainState, batch: dict):
        keys = row_keys(jax.random.fold_in(state.rng, state.step), _rows(batch), axis_name)
        counts, weights = _global_counts(loss_fn, state.params, batch, keys, axis_name)
        if grad_accum_steps == 1:
            grads, totals = gradients(state.params, batch, keys, counts)
        else:
            def accumulate(total, micro):
                return jax.tree_util.tree_map(jnp.add, total, gradients(state.params, *micro, counts)), None

            micro = _micro_batches((batch, keys), grad_accum_steps)
            first = jax.tree_util.tree_map(lambda x: x[0], micro)
            zeros = jax.eval_shape(gradients, state.params, *first, counts)
            zeros = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), zeros)
            (grads, totals), _ = jax.lax.scan(accumulate, zeros, micro)
        if axis_name is not None:
            grads, totals = jax.lax.psum((grads, totals), axis_name)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        lr = learning_rate(state.step) if callable(learning_rate) else learning_rate
        metrics = {**_metrics(totals, counts, weights), "grad_norm": optax.tree.norm(grads),
                   "learning_rate": jnp.asarray(lr, jnp.float32)}
        return TrainState(state.step + 1, params, opt_state, state.rng), metrics

    return train_step


def make_eval_step(loss_fn: LossFn, axis_name: str | None = None):
    """`eval_step(params, batch, rng) -> {name: LossTerm}`: each term's sum and count over the global batch.

    `rng` uint32 (2,) replaces `fold_in(state.rng, state.step)` of the train step (one key per batch).
    Sums and counts, not means, so that several batches pool into one mean (`pooled_metrics`).
    """
    def eval_step(params, batch, rng):
        terms = loss_fn(params, batch, row_keys(rng, _rows(batch), axis_name))
        if axis_name is not None:
            terms = {name: term._replace(total=jax.lax.psum(term.total, axis_name),
                                         count=jax.lax.psum(term.count, axis_name))
                     for name, term in terms.items()}
        return terms
    return eval_step


def pooled_metrics(batch_terms: Iterable[dict[str, LossTerm]]) -> dict[str, float]:
    """`loss` and each term's mean over all the batches of `batch_terms` (host values of `eval_step`).

    Every term's sums and counts are added over the batches and divided once, so a batch weighs
    by its labelled tokens (or elements), as in one step over all of them, not by 1 / batches.
    Returns {} for no batches.
    """
    totals: dict[str, float] = {}
    counts: dict[str, float] = {}
    weights: dict[str, float] = {}
    for terms in batch_terms:
        for name, term in terms.items():
            totals[name] = totals.get(name, 0.0) + float(term.total)
            counts[name] = counts.get(name, 0.0) + float(term.count)
            weights[name] = float(term.weight)
    if not totals:
        return {}
    means = {name: totals[name] / max(counts[name], 1.0) for name in totals}
    return {"loss": sum(weights[name] * means[name] for name in means), **means}
