"""DexVLA's fusion of the VLM hidden states into the action expert's condition vector.

`cond = FiLM(input_action_proj(prompt), reasoning_action_proj(reasoning)) + mean(prompt)`,
where the projectors mean-pool their tokens and FiLM is `x * (1 + Linear(c)) + Linear(c)`
with zero-initialised linears (so a fresh FiLM passes the prompt embedding through).
Token sets are boolean masks over the sequence: no Python loops over the batch and
no data-dependent shapes, so everything jits. Param names mirror DexVLA's keys
(`input_action_proj.mlps.{0,2}`, `reasoning_action_proj.mlps.{0,2}`, `reasoning_film.{scale_fc,shift_fc}`).

Axes: B batch, L tokens, D VLM width, N generated tokens.
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from pointvla_jax.models.tokens import IGNORE_INDEX


def masked_mean(x: Float[Array, "B L D"], mask: Bool[Array, "B L"]) -> Float[Array, "B D"]:
    """Mean over the masked tokens of each row; an empty row gives zeros (torch would give NaN)."""
    mask = mask.astype(x.dtype)[..., None]
    return (x * mask).sum(axis=1) / jnp.maximum(mask.sum(axis=1), 1)


def prompt_reasoning_masks(
    labels: Int[Array, "B L"], attention_mask: Bool[Array, "B L"], ignore_index: int = IGNORE_INDEX
) -> tuple[Bool[Array, "B L"], Bool[Array, "B L"]]:
    """DexVLA's split of a training sequence: the prompt ends where labels first switch
    between `ignore_index` and real targets; the answer (reasoning) is everything after.

    As DexVLA, a row without a switch puts only its first token in the prompt. Padding
    (attention_mask 0) belongs to neither set — DexVLA skips the left padding by counting pad tokens.
    """
    ignored = (labels == ignore_index).astype(jnp.int32)
    end = jnp.argmax(ignored[:, :-1] != ignored[:, 1:], axis=1) + 1
    slots = jnp.arange(labels.shape[1])[None]
    valid = attention_mask.astype(bool)
    return valid & (slots < end[:, None]), valid & (slots >= end[:, None])


def generation_masks(
    attention_mask: Bool[Array, "B L"], num_tokens: Int[Array, " B"], max_new_tokens: int
) -> tuple[Bool[Array, "B L+N"], Bool[Array, "B L+N"]]:
    """Masks over `concat(prompt_hidden, generated_hidden)` of `greedy_generate`: the whole prompt,
    and the generated tokens that were fed back (all but the last), as DexVLA's evaluate uses them."""
    batch = attention_mask.shape[0]
    fed = jnp.arange(max_new_tokens)[None] < (num_tokens[:, None] - 1)
    prompt = jnp.concatenate([attention_mask.astype(bool), jnp.zeros((batch, max_new_tokens), bool)], axis=1)
    reasoning = jnp.concatenate([jnp.zeros(attention_mask.shape, bool), fed], axis=1)
    return prompt, reasoning


class ActionProjector(nn.Module):
    """Mean-pool the masked tokens, then Linear(D, D), GELU (exact), Linear(D, out_dim)."""

    out_dim: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, hidden: Float[Array, "B L D"], mask: Bool[Array, "B L"]) -> Float[Array, "B out"]:
        x = masked_mean(hidden.astype(self.dtype), mask)
        x = nn.gelu(nn.Dense(hidden.shape[-1], dtype=self.dtype, name="mlps_0")(x), approximate=False)
        return nn.Dense(self.out_dim, dtype=self.dtype, name="mlps_2")(x)


class FiLM(nn.Module):
    """`x * (1 + scale_fc(c)) + shift_fc(c)`, both linears zero-initialised."""

    features: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: Float[Array, "B F"], condition: Float[Array, "B C"]) -> Float[Array, "B F"]:
        dense = lambda name: nn.Dense(self.features, dtype=self.dtype, kernel_init=nn.initializers.zeros,  # noqa: E731
                                      bias_init=nn.initializers.zeros, name=name)
        return x * (1 + dense("scale_fc")(condition)) + dense("shift_fc")(condition)


class DexVLAFusion(nn.Module):
    """Hidden states + token masks → the action expert's condition (B, D).

    `using_film=False` is DexVLA's fallback: the mean of the prompt's hidden states only.
    """

    hidden_size: int
    using_film: bool = True
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, hidden: Float[Array, "B L D"], prompt_mask: Bool[Array, "B L"],
                 reasoning_mask: Bool[Array, "B L"]) -> Float[Array, "B D"]:
        identity = masked_mean(hidden.astype(self.dtype), prompt_mask)
        if not self.using_film:
            return identity
        prompt = ActionProjector(self.hidden_size, self.dtype, name="input_action_proj")(hidden, prompt_mask)
        reasoning = ActionProjector(self.hidden_size, self.dtype, name="reasoning_action_proj")(hidden, reasoning_mask)
        return FiLM(self.hidden_size, self.dtype, name="reasoning_film")(prompt, reasoning) + identity
