"""The Qwen2 language model of Qwen2-VL: GQA attention with M-RoPE, RMSNorm, SwiGLU, KV cache.

Einsum axes (see attention.py): B batch, T query tokens, S key slots, N heads,
K kv heads, H head dim, D width. Param names mirror transformers' `model.*` keys.
"""

from __future__ import annotations

from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from pointvla_jax.models.attention import attention
from pointvla_jax.models.lora import LoRAConfig, lora_dense
from pointvla_jax.models.qwen2_vl_config import Qwen2VLTextConfig, activation
from pointvla_jax.models.remat import remat_block
from pointvla_jax.models.rope import apply_rotary


class KVCache(NamedTuple):
    """Keys/values of every layer for S slots; `valid` marks real (non-padding) slots.

    All rows share one write position `index` (prompts are left-padded to a common
    length), so decoding writes one slot per step for the whole batch.
    """

    keys: tuple[Float[Array, "B S K H"], ...]
    values: tuple[Float[Array, "B S K H"], ...]
    valid: Bool[Array, "B S"]
    index: Int[Array, ""]

    @classmethod
    def empty(cls, config: Qwen2VLTextConfig, batch: int, size: int, dtype=jnp.float32) -> "KVCache":
        shape = (batch, size, config.num_key_value_heads, config.head_dim)
        zeros = tuple(jnp.zeros(shape, dtype) for _ in range(config.num_hidden_layers))
        return cls(zeros, zeros, jnp.zeros((batch, size), bool), jnp.zeros((), jnp.int32))


class RMSNorm(nn.Module):
    eps: float = 1e-6
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: Float[Array, "... D"]) -> Float[Array, "... D"]:
        scale = self.param("scale", nn.initializers.ones, (x.shape[-1],))
        x32 = x.astype(jnp.float32)
        normed = x32 * jax.lax.rsqrt(jnp.mean(x32 * x32, axis=-1, keepdims=True) + self.eps)
        # transformers rounds to the input dtype before the weight multiply.
        return (scale.astype(self.dtype) * normed.astype(x.dtype)).astype(self.dtype)


class Attention(nn.Module):
    config: Qwen2VLTextConfig
    dtype: jnp.dtype = jnp.float32
    implementation: str = "xla"  # attention.ATTENTION_IMPLEMENTATIONS
    lora: LoRAConfig | None = None  # adapters on the projections it targets (models/lora.py)

    @nn.compact
    def __call__(self, x: Float[Array, "B T D"], cos: Float[Array, "B T H"], sin: Float[Array, "B T H"],
                 mask: Bool[Array, "B 1 T S"], cache: tuple[Array, Array] | None = None,
                 index: Int[Array, ""] | None = None):
        cfg = self.config
        batch, length, _ = x.shape
        n, k_heads, h = cfg.num_attention_heads, cfg.num_key_value_heads, cfg.head_dim
        dense = lambda width, name, bias=True: lora_dense(self.lora, name, width, use_bias=bias,  # noqa: E731
                                                          dtype=self.dtype)
        q = dense(n * h, "q_proj")(x).reshape(batch, length, n, h)
        k = dense(k_heads * h, "k_proj")(x).reshape(batch, length, k_heads, h)
        v = dense(k_heads * h, "v_proj")(x).reshape(batch, length, k_heads, h)
        q, k = apply_rotary(q, cos, sin), apply_rotary(k, cos, sin)
        if cache is not None:
            k = jax.lax.dynamic_update_slice(cache[0], k.astype(cache[0].dtype), (0, index, 0, 0))
            v = jax.lax.dynamic_update_slice(cache[1], v.astype(cache[1].dtype), (0, index, 0, 0))
            cache = (k, v)
        out = attention(q, k.astype(q.dtype), v.astype(q.dtype), mask, self.implementation)
        out = dense(cfg.hidden_size, "o_proj", bias=False)(out.reshape(batch, length, n * h))
        return out, cache


class Mlp(nn.Module):
    """SwiGLU: down(act(gate(x)) * up(x))."""

    config: Qwen2VLTextConfig
    dtype: jnp.dtype = jnp.float32
    lora: LoRAConfig | None = None

    @nn.compact
    def __call__(self, x: Float[Array, "B T D"]) -> Float[Array, "B T D"]:
        cfg = self.config
        dense = lambda width, name: lora_dense(self.lora, name, width, use_bias=False, dtype=self.dtype)  # noqa: E731
        gated = activation(cfg.hidden_act)(dense(cfg.intermediate_size, "gate_proj")(x))
        return dense(cfg.hidden_size, "down_proj")(gated * dense(cfg.intermediate_size, "up_proj")(x))


class DecoderLayer(nn.Module):
    config: Qwen2VLTextConfig
    dtype: jnp.dtype = jnp.float32
    attention: str = "xla"
    lora: LoRAConfig | None = None

    @nn.compact
    def __call__(self, x, cos, sin, mask, cache=None, index=None):
        eps = self.config.rms_norm_eps
        attn_out, cache = Attention(self.config, self.dtype, self.attention, self.lora, name="self_attn")(
            RMSNorm(eps, self.dtype, name="input_layernorm")(x), cos, sin, mask, cache, index)
        x = x + attn_out
        mlp = Mlp(self.config, self.dtype, self.lora, name="mlp")
        x = x + mlp(RMSNorm(eps, self.dtype, name="post_attention_layernorm")(x))
        return x, cache


class TextModel(nn.Module):
    """Token embedding, decoder layers and the final norm (transformers' `Qwen2VLTextModel`).

    `remat` (remat.REMAT_POLICIES) rematerialises each decoder layer; `attention` picks the
    attention implementation (attention.ATTENTION_IMPLEMENTATIONS). Neither changes the params.
    """

    config: Qwen2VLTextConfig
    dtype: jnp.dtype = jnp.float32
    remat: str = "none"
    attention: str = "xla"
    lora: LoRAConfig | None = None  # LoRA on the decoder layers' projections (models/lora.py)

    def setup(self):
        cfg = self.config
        self.embed_tokens = nn.Embed(cfg.vocab_size, cfg.hidden_size, dtype=self.dtype)
        layer = remat_block(DecoderLayer, self.remat)
        # layers_{i}
        self.layers = [layer(cfg, self.dtype, self.attention, self.lora) for _ in range(cfg.num_hidden_layers)]
        self.norm = RMSNorm(cfg.rms_norm_eps, self.dtype)

    def embed(self, ids: Int[Array, "B T"]) -> Float[Array, "B T D"]:
        return self.embed_tokens(ids)

    def attend(self, hidden: Float[Array, "B T D"]) -> Float[Array, "B T V"]:
        """Logits through the transposed embedding (tied lm_head)."""
        return self.embed_tokens.attend(hidden)

    def __call__(self, embeds: Float[Array, "B T D"], cos: Float[Array, "B T H"], sin: Float[Array, "B T H"],
                 mask: Bool[Array, "B 1 T S"], cache: KVCache | None = None):
        """Returns the final-norm hidden states (B, T, D) and the updated cache (or None)."""
        x = embeds.astype(self.dtype)
        new_keys, new_values = [], []
        for i, layer in enumerate(self.layers):
            layer_cache = None if cache is None else (cache.keys[i], cache.values[i])
            x, layer_cache = layer(x, cos, sin, mask, layer_cache, None if cache is None else cache.index)
            if cache is not None:
                new_keys.append(layer_cache[0])
                new_values.append(layer_cache[1])
        if cache is not None:
            cache = cache._replace(keys=tuple(new_keys), values=tuple(new_values),
                                   index=cache.index + embeds.shape[1])
        return self.norm(x), cache
