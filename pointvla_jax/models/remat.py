"""Rematerialisation of the repeated blocks (ViT blocks, LM decoder layers, ScaleDP blocks).

A block wrapped by `remat_block(cls, policy)` keeps fewer of its activations for the
backward pass and recomputes the rest there: the same numbers, less memory, more compute.

  none   every activation kept (plain autodiff)
  full   only the block's inputs kept; the whole block runs again in the backward pass
  dots   the outputs of matmuls without batch dimensions kept (the Dense projections,
         `jax.checkpoint_policies.dots_with_no_batch_dims_saveable`); the attention
         logits and probabilities, norms and activations recomputed

`flax.linen.remat` lifts the class, so a wrapped block built with the same `name` has the same
parameter tree: checkpoints and converted weights load whatever the policy.
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax

REMAT_POLICIES = ("none", "full", "dots")


def check_remat_policy(policy: str, where: str = "remat") -> None:
    if policy not in REMAT_POLICIES:
        raise ValueError(f"{where}={policy!r}: unknown rematerialisation policy; expected one of {REMAT_POLICIES} "
                         "(none: keep every activation, full: recompute each block, dots: keep its matmul outputs)")


@functools.cache
def remat_block(block: type[nn.Module], policy: str) -> type[nn.Module]:
    """`block` (a flax.linen Module class) with its `__call__` rematerialised under `policy` (REMAT_POLICIES)."""
    check_remat_policy(policy)
    if policy == "none":
        return block
    checkpoint_policy = jax.checkpoint_policies.dots_with_no_batch_dims_saveable if policy == "dots" else None
    return nn.remat(block, policy=checkpoint_policy)
