"""The point-cloud injector (PointVLA §3.2): adds 3D features into a few blocks of a frozen expert.

The point encoder's scene embedding is projected to the expert width once per
action chunk. In every injected block, an action-embedding bottleneck
compresses that block's action tokens (their number grows with the chunk
length) into one vector of the expert width, aligned with the point embedding;
a per-block MLP adapter reads both and its output is added to every action
token. The adapter's last layer starts at zero, so an untrained injector
leaves the pre-trained expert's output unchanged, bit for bit (ControlNet-style).

Axes: B batch, T action tokens, D expert width, R bottleneck width per token.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from pointvla_jax.models.point_encoder import MultiStagePointEncoder


class BlockInjector(nn.Module):
    """Bottleneck + adapter of one injected block: (B, T, D) tokens, (B, D) points → (B, D) addend."""

    width: int
    bottleneck_dim: int
    hidden_dim: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, tokens: Float[Array, "B T D"], point_embedding: Float[Array, "B D"]) -> Float[Array, "B D"]:
        batch, num_tokens, _ = tokens.shape
        compressed = nn.Dense(self.bottleneck_dim, dtype=self.dtype, name="bottleneck_in")(tokens)
        action_embedding = nn.Dense(self.width, dtype=self.dtype, name="bottleneck_out")(
            compressed.reshape(batch, num_tokens * self.bottleneck_dim))
        fused = jnp.concatenate([point_embedding.astype(action_embedding.dtype), action_embedding], axis=-1)
        hidden = nn.gelu(nn.Dense(self.hidden_dim, dtype=self.dtype, name="adapter_in")(fused), approximate=True)
        return nn.Dense(self.width, dtype=self.dtype, kernel_init=nn.initializers.zeros,
                        bias_init=nn.initializers.zeros, name="adapter_out")(hidden)


class PointInjector(nn.Module):
    """Point encoder, channel projection and one `BlockInjector` per injected block."""

    inject_blocks: Sequence[int]
    width: int
    point_hidden_dim: int = 128
    point_out_dim: int = 128
    point_stages: int = 4
    bottleneck_dim: int = 32
    adapter_hidden_dim: int | None = None
    dtype: jnp.dtype = jnp.float32
    # False: the equal-capacity ablation (`ScaleDPConfig.point_input="constant"`): the encoder reads one point
    # at the origin for every sample, so the injector adds with every parameter but nothing of the scene.
    read_scene: bool = True

    def setup(self):
        self.point_encoder = MultiStagePointEncoder(self.point_hidden_dim, self.point_out_dim, self.point_stages,
                                                    dtype=self.dtype)
        self.point_proj = nn.Dense(self.width, dtype=self.dtype)
        self.blocks = {
            str(index): BlockInjector(self.width, self.bottleneck_dim, self.adapter_hidden_dim or self.width // 2,
                                      dtype=self.dtype)
            for index in self.inject_blocks
        }

    def encode(self, points: Float[Array, "B N C"], mask: Bool[Array, "B N"] | None
               ) -> tuple[Float[Array, "B D"], Bool[Array, " B"]]:
        """The projected scene embedding (B, D) and whether each sample has any valid point (B,)."""
        if self.read_scene:
            scene = self.point_encoder(points, mask)
        else:
            scene = self.point_encoder(jnp.zeros((points.shape[0], 1, points.shape[2]), points.dtype), None)
        has_points = jnp.ones(points.shape[:1], bool) if mask is None else jnp.any(mask, axis=1)
        return self.point_proj(scene), has_points

    def initialize(self, horizon: int, point_dim: int) -> None:
        """Touches every submodule once, so `init(..., method=PointInjector.initialize)` builds all parameters."""
        embedding, has_points = self.encode(jnp.zeros((1, 1, point_dim), jnp.float32), None)
        for index in self.inject_blocks:
            self.inject(index, jnp.zeros((1, horizon, self.width), jnp.float32), embedding, has_points)

    def inject(self, block_index: int, tokens: Float[Array, "B T D"], point_embedding: Float[Array, "B D"],
               has_points: Bool[Array, " B"]) -> Float[Array, "B T D"]:
        """Tokens of block `block_index` with the point features added (unchanged where has_points is False)."""
        addend = self.blocks[str(block_index)](tokens, point_embedding)
        addend = jnp.where(has_points[:, None], addend, 0.0)
        return tokens + addend[:, None, :].astype(tokens.dtype)
