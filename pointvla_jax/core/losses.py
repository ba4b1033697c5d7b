"""Losses as (sum, count) terms, so that any split of a batch divides once, by the global count.

A mean over masked elements (labelled tokens, chunk elements) is not the mean of the means
of the batch's parts when the parts count differently: a device whose rows have short
reasoning would weigh its few tokens like another's many. A loss function therefore
returns, per part of the objective, the sum over its batch and how many elements that sum
counts; the train step adds both over devices, processes and accumulation micro-batches
and divides once (`training/train_step.py`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class LossTerm(NamedTuple):
    """One part of an objective over a batch.

    total: float32 () the sum over the counted elements of the batch; count: float32 () how many
    elements the mean divides by (a function of the batch only, never of the parameters);
    weight: Python float, the term's factor in the objective.
    """

    total: jax.Array
    count: jax.Array
    weight: float = 1.0


def term_mean(total: jax.Array, count: jax.Array) -> jax.Array:
    """total / count, 0 where nothing was counted (a batch without labelled tokens)."""
    return total / jnp.maximum(count, 1.0)


def weighted_means(terms: dict[str, LossTerm]) -> tuple[jax.Array, dict[str, jax.Array]]:
    """(Σ weight · mean, {name: mean}) of terms whose totals and counts already cover the whole batch."""
    means = {name: term_mean(term.total, term.count) for name, term in terms.items()}
    return sum(term.weight * means[name] for name, term in terms.items()), means
