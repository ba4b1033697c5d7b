"""Rotary position embeddings: the 1D/multimodal (M-RoPE) text variant and the 2D vision variant.

Einsum axes as in `attention.py`; here B batch, T tokens, N heads, H head dim.
Angles are computed in float32 whatever the compute dtype, as transformers does.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax.numpy as jnp
from jaxtyping import Array, Float, Int


def inverse_frequencies(dim: int, theta: float) -> Float[Array, " half_dim"]:
    """`1 / theta^(2i/dim)` for i < dim/2 (float32)."""
    return 1.0 / (theta ** (jnp.arange(0, dim, 2, dtype=jnp.float32) / dim))


def rotate_half(x: Float[Array, "... H"]) -> Float[Array, "... H"]:
    half = x.shape[-1] // 2
    return jnp.concatenate([-x[..., half:], x[..., :half]], axis=-1)


def apply_rotary(
    x: Float[Array, "B T N H"], cos: Float[Array, "B T H"], sin: Float[Array, "B T H"]
) -> Float[Array, "B T N H"]:
    """Rotate (q or k) by the given angles; math in float32, result in x's dtype."""
    out = x.astype(jnp.float32) * cos[:, :, None] + rotate_half(x.astype(jnp.float32)) * sin[:, :, None]
    return out.astype(x.dtype)


def mrope_cos_sin(
    positions: Int[Array, "3 B T"], head_dim: int, theta: float, mrope_section: Sequence[int]
) -> tuple[Float[Array, "B T H"], Float[Array, "B T H"]]:
    """Multimodal RoPE of Qwen2-VL: frequency band i takes its position from axis t, h or w.

    `mrope_section` splits the head_dim/2 frequencies into (t, h, w) bands; text
    tokens carry the same position on all three axes, so for them this is plain RoPE.
    """
    if sum(mrope_section) != head_dim // 2:
        raise ValueError(f"mrope_section {tuple(mrope_section)} must sum to head_dim/2 = {head_dim // 2}")
    inv_freq = inverse_frequencies(head_dim, theta)
    axis_of_band = jnp.repeat(jnp.arange(3), jnp.asarray(mrope_section), total_repeat_length=head_dim // 2)
    # (B, T, H/2): each frequency uses the position of its own axis.
    pos = jnp.moveaxis(positions, 0, -1).astype(jnp.float32)[..., axis_of_band]
    freqs = pos * inv_freq
    angles = jnp.concatenate([freqs, freqs], axis=-1)
    return jnp.cos(angles), jnp.sin(angles)


def vision_cos_sin(
    hw_positions: Int[Array, "P 2"], head_dim: int, theta: float
) -> tuple[Float[Array, "P H"], Float[Array, "P H"]]:
    """Axial 2D RoPE of the Qwen2-VL ViT: half the bands rotate by row, half by column."""
    inv_freq = inverse_frequencies(head_dim // 2, theta)
    freqs = hw_positions.astype(jnp.float32)[:, :, None] * inv_freq  # (P, 2, H/4)
    freqs = freqs.reshape(freqs.shape[0], -1)  # [h bands, w bands]
    angles = jnp.concatenate([freqs, freqs], axis=-1)
    return jnp.cos(angles), jnp.sin(angles)
