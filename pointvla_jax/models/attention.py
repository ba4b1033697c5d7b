"""Scaled dot-product attention shared by the action expert and the language model.

Einsum axes:
  B batch, T query tokens, S key tokens, N query heads, K key/value heads,
  G query heads per key/value head (N = K * G), H head dim.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

# "xla": the einsums below; "dot_product_attention": `jax.nn.dot_product_attention` with
# implementation=None, JAX's choice of kernel (XLA's on CPU and TPU; JAX 0.10 picks XLA on GPUs too).
ATTENTION_IMPLEMENTATIONS = ("xla", "dot_product_attention")


def check_attention_implementation(implementation: str, where: str = "attention") -> None:
    if implementation not in ATTENTION_IMPLEMENTATIONS:
        raise ValueError(f"{where}={implementation!r}: unknown attention implementation; expected one of "
                         f"{ATTENTION_IMPLEMENTATIONS}")


def attention(
    q: Float[Array, "B T N H"],
    k: Float[Array, "B S K H"],
    v: Float[Array, "B S K H"],
    mask: Bool[Array, "B 1|N T S"] | None = None,
    implementation: str = "xla",
) -> Float[Array, "B T N H"]:
    """`dot_product_attention`'s result (same shapes, dtypes and fully-masked rows) by `implementation`
    (one of ATTENTION_IMPLEMENTATIONS)."""
    if implementation == "xla":
        return dot_product_attention(q, k, v, mask)
    check_attention_implementation(implementation)
    out = jax.nn.dot_product_attention(q, k, v, mask=mask, implementation=None)
    if mask is None:
        return out
    # jax.nn gives a query with no key to attend to the mean of all values; this module gives zeros.
    attends = jnp.any(mask, axis=-1)  # (B, 1|N, T)
    return jnp.where(jnp.swapaxes(attends, 1, 2)[..., None], out, jnp.zeros((), out.dtype))


def dot_product_attention(
    q: Float[Array, "B T N H"],
    k: Float[Array, "B S K H"],
    v: Float[Array, "B S K H"],
    mask: Bool[Array, "B 1|N T S"] | None = None,
) -> Float[Array, "B T N H"]:
    """Softmax attention with grouped-query support (K divides N).

    Logits and softmax run in float32 whatever the input dtype, as PyTorch's
    SDPA math path does for half-precision inputs; the result has q's dtype.
    `mask` is True where a query may attend to a key; a query row whose keys are
    all masked gets zeros rather than NaN.
    """
    batch, q_len, num_heads, head_dim = q.shape
    num_kv_heads = k.shape[2]
    if num_heads % num_kv_heads:
        raise ValueError(f"{num_heads} query heads are not a multiple of {num_kv_heads} kv heads")
    q = q.reshape(batch, q_len, num_kv_heads, num_heads // num_kv_heads, head_dim)
    scale = head_dim**-0.5
    logits = jnp.einsum("BTKGH,BSKH->BKGTS", q, k, preferred_element_type=jnp.float32) * scale
    if mask is not None:
        mask = mask.reshape(batch, -1, 1, *mask.shape[-2:]) if mask.shape[1] == 1 else mask.reshape(
            batch, num_kv_heads, num_heads // num_kv_heads, *mask.shape[-2:])
        logits = jnp.where(mask, logits, jnp.finfo(jnp.float32).min)
    probs = jax.nn.softmax(logits, axis=-1)
    if mask is not None:
        probs = jnp.where(mask, probs, 0.0)
    out = jnp.einsum("BKGTS,BSKH->BTKGH", probs.astype(v.dtype), v)
    return out.reshape(batch, q_len, num_heads, head_dim)


def causal_padding_mask(
    key_valid: Bool[Array, "B S"],
    query_positions: Int[Array, "B T"] | Int[Array, " T"],
) -> Bool[Array, "B 1 T S"]:
    """Mask for causal attention over a left-padded (or cached) key sequence.

    Query t sits at slot `query_positions[t]` of the key sequence: it may attend
    to key s when s <= that slot and the key is a real token (`key_valid`). With
    a KV cache the same mask covers prefill (slots 0..T-1) and decoding (one slot).
    """
    slots = jnp.arange(key_valid.shape[1])
    query_positions = jnp.broadcast_to(query_positions, (key_valid.shape[0], query_positions.shape[-1]))
    causal = slots[None, None, :] <= query_positions[:, :, None]
    return (causal & key_valid[:, None, :])[:, None]


def segment_mask(segment_ids: Int[Array, "B S"]) -> Bool[Array, "B 1 S S"]:
    """Bidirectional block-diagonal mask: tokens attend within their own segment only.

    The packed equivalent of variable-length attention (`cu_seqlens`): e.g. the
    patches of several images concatenated into one sequence.
    """
    return (segment_ids[:, :, None] == segment_ids[:, None, :])[:, None]
