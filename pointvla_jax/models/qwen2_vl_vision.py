"""The Qwen2-VL vision tower: 14px patches, 2D RoPE ViT blocks, 2x2 patch merger.

All images of a batch are packed into one sequence of patches (as transformers'
processor emits them); each image (each temporal frame of it) attends only to
itself, through a block-diagonal mask (optionally per group of images, see `groups`).
The per-patch layout is computed from `image_grid_thw` inside the graph, so images of
any size go through one jit.

Einsum axes: G groups of images, P patches, E vision width, N heads, H head dim (see attention.py).
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from pointvla_jax.models.attention import attention, segment_mask
from pointvla_jax.models.qwen2_vl_config import Qwen2VLVisionConfig, activation
from pointvla_jax.models.remat import remat_block
from pointvla_jax.models.rope import apply_rotary, vision_cos_sin


def patch_layout(
    grid_thw: Int[Array, "I 3"], num_patches: int, merge: int
) -> tuple[Int[Array, " P"], Int[Array, "P 2"]]:
    """Per patch: the id of its (image, frame) segment and its (row, column) in the image.

    Patches come in the processor's order: image by image, frame by frame, and
    inside a frame `merge x merge` blocks row-major, each block row-major.
    """
    t, h, w = grid_thw[:, 0], grid_thw[:, 1], grid_thw[:, 2]
    ends = jnp.cumsum(t * h * w)
    starts = ends - t * h * w
    p = jnp.arange(num_patches)
    img = jnp.clip(jnp.searchsorted(ends, p, side="right"), 0, grid_thw.shape[0] - 1)
    local = p - starts[img]
    frame_len = h[img] * w[img]
    frame, j = local // frame_len, local % frame_len
    block, r = j // (merge * merge), j % (merge * merge)
    blocks_per_row = w[img] // merge
    rows = (block // blocks_per_row) * merge + r // merge
    cols = (block % blocks_per_row) * merge + r % merge
    segment = starts[img] + frame * frame_len
    return segment, jnp.stack([rows, cols], axis=-1)


class VisionBlock(nn.Module):
    config: Qwen2VLVisionConfig
    dtype: jnp.dtype = jnp.float32
    attention: str = "xla"  # attention.ATTENTION_IMPLEMENTATIONS

    @nn.compact
    def __call__(self, x: Float[Array, "G P E"], cos: Float[Array, "G P H"], sin: Float[Array, "G P H"],
                 mask: Bool[Array, "G 1 P P"]) -> Float[Array, "G P E"]:
        cfg = self.config
        width = x.shape[-1]
        attn = _Attention(cfg.num_heads, self.dtype, self.attention, name="attn")
        x = x + attn(nn.LayerNorm(1e-6, dtype=self.dtype, name="norm1")(x), cos, sin, mask)
        mlp = _Mlp(int(width * cfg.mlp_ratio), width, cfg.hidden_act, self.dtype, name="mlp")
        return x + mlp(nn.LayerNorm(1e-6, dtype=self.dtype, name="norm2")(x))


class _Attention(nn.Module):
    num_heads: int
    dtype: jnp.dtype
    implementation: str

    @nn.compact
    def __call__(self, x, cos, sin, mask):
        groups, num_patches, width = x.shape
        qkv = nn.Dense(3 * width, dtype=self.dtype, name="qkv")(x)
        q, k, v = jnp.moveaxis(qkv.reshape(groups, num_patches, 3, self.num_heads, -1), 2, 0)
        q, k = apply_rotary(q, cos, sin), apply_rotary(k, cos, sin)
        out = attention(q, k, v, mask, self.implementation)
        return nn.Dense(width, dtype=self.dtype, name="proj")(out.reshape(groups, num_patches, width))


class _Mlp(nn.Module):
    hidden: int
    width: int
    act: str
    dtype: jnp.dtype

    @nn.compact
    def __call__(self, x):
        x = activation(self.act)(nn.Dense(self.hidden, dtype=self.dtype, name="fc1")(x))
        return nn.Dense(self.width, dtype=self.dtype, name="fc2")(x)


class _PatchEmbed(nn.Module):
    # A Conv3d whose stride equals its kernel, applied to one patch, is a Dense over the flat patch.
    width: int
    dtype: jnp.dtype

    @nn.compact
    def __call__(self, x):
        return nn.Dense(self.width, use_bias=False, dtype=self.dtype, name="proj")(x.astype(self.dtype))


class PatchMerger(nn.Module):
    """LayerNorm, then each 2x2 block of patches (consecutive in the packed order) → one LM token."""

    out_dim: int
    merge: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: Float[Array, "P E"]) -> Float[Array, "P/4 D"]:
        x = nn.LayerNorm(1e-6, dtype=self.dtype, name="ln_q")(x)
        x = x.reshape(-1, x.shape[-1] * self.merge**2)
        x = nn.gelu(nn.Dense(x.shape[-1], dtype=self.dtype, name="mlp_0")(x), approximate=False)
        return nn.Dense(self.out_dim, dtype=self.dtype, name="mlp_2")(x)


class VisionTower(nn.Module):
    """Qwen2-VL ViT. Param names mirror transformers' `visual.*` keys.

    `remat` (remat.REMAT_POLICIES) rematerialises each block; `attention` picks the attention
    implementation (attention.ATTENTION_IMPLEMENTATIONS). Neither changes the params.
    """

    config: Qwen2VLVisionConfig
    dtype: jnp.dtype = jnp.float32
    remat: str = "none"
    attention: str = "xla"

    @nn.compact
    def __call__(self, pixel_values: Float[Array, "P patch"], grid_thw: Int[Array, "I 3"],
                 groups: int = 1) -> Float[Array, "P/4 D"]:
        """pixel_values: float (patches, C*T*14*14) in the processor's order; grid_thw: int (images, 3)
        as (t, h, w) in patches. Returns the merged image tokens, (patches / merge^2, LM width).

        `groups` > 1 splits the packed images into that many consecutive groups of equal patch
        count (e.g. one per batch row, when every row has the same cameras and sizes) that
        attend separately: the same result, with attention cost divided by `groups`.
        """
        cfg = self.config
        num_patches = pixel_values.shape[0]
        if pixel_values.shape[-1] != cfg.patch_dim:
            raise ValueError(f"pixel_values has patches of length {pixel_values.shape[-1]}, the vision "
                             f"config expects {cfg.patch_dim} (channels*temporal_patch*patch^2)")
        if num_patches % groups or grid_thw.shape[0] % groups:
            raise ValueError(f"{num_patches} patches of {grid_thw.shape[0]} images do not split into {groups} groups")
        x = _PatchEmbed(cfg.embed_dim, self.dtype, name="patch_embed")(pixel_values)
        x = x.reshape(groups, num_patches // groups, -1)
        layout = functools.partial(patch_layout, num_patches=num_patches // groups, merge=cfg.spatial_merge_size)
        segment, hw = jax.vmap(layout)(grid_thw.reshape(groups, -1, 3))
        cos, sin = vision_cos_sin(hw.reshape(-1, 2), cfg.embed_dim // cfg.num_heads, cfg.rope_theta)
        cos, sin = cos.reshape(*x.shape[:2], -1), sin.reshape(*x.shape[:2], -1)
        mask = segment_mask(segment)
        block = remat_block(VisionBlock, self.remat)
        for i in range(cfg.depth):
            x = block(cfg, self.dtype, self.attention, name=f"blocks_{i}")(x, cos, sin, mask)
        return PatchMerger(cfg.hidden_size, cfg.spatial_merge_size, self.dtype, name="merger")(
            x.reshape(num_patches, -1))
