"""Qwen2-VL (vision tower + Qwen2 LM) in Flax linen, with a KV cache and a jit-compiled greedy decoder.

`Qwen2VL.__call__` equals transformers' `Qwen2VLModel` last_hidden_state (after the
final norm): image features are scattered into the `<|image_pad|>` tokens, and
positions follow transformers' `get_rope_index` (M-RoPE over t/h/w for image
tokens, 1D for text, padding skipped) — computed in the graph, so one jit serves
any image sizes with the same number of patches and tokens.

Einsum axes as in attention.py: B batch, T/L tokens, D width, V vocabulary.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from pointvla_jax.models.attention import causal_padding_mask
from pointvla_jax.models.inference_layout import flax_params
from pointvla_jax.models.lora import LoRAConfig
from pointvla_jax.models.qwen2_vl_config import Qwen2VLConfig
from pointvla_jax.models.qwen2_vl_lm import KVCache, TextModel
from pointvla_jax.models.qwen2_vl_vision import VisionTower
from pointvla_jax.models.rope import mrope_cos_sin


def mrope_positions(
    input_ids: Int[Array, "B L"], attention_mask: Bool[Array, "B L"], image_grid_thw: Int[Array, "I 3"] | None,
    image_token_id: int, merge: int,
) -> tuple[Int[Array, "3 B L"], Int[Array, " B"]]:
    """transformers' `get_rope_index`, vectorised: (t, h, w) positions and each row's next free position.

    A run of consecutive image tokens is one image (images are taken in batch-row
    order, as the packed pixel_values are); its tokens sit at start + (t, row, col)
    of the merged grid, and the text after it starts at start + max(h, w) / merge.
    Padding gets position 0.
    """
    valid = attention_mask.astype(bool)
    batch, length = input_ids.shape
    is_img = (input_ids == image_token_id) & valid
    if image_grid_thw is None:
        is_img = jnp.zeros_like(is_img)
        image_grid_thw = jnp.ones((1, 3), jnp.int32) * merge
    prev = jnp.pad(is_img[:, :-1], ((0, 0), (1, 0)))
    nxt = jnp.pad(is_img[:, 1:], ((0, 0), (0, 1)))
    run_start, run_end = is_img & ~prev, is_img & ~nxt
    image_index = jnp.cumsum(run_start.reshape(-1)).reshape(batch, length) - 1
    grid = image_grid_thw[jnp.clip(image_index, 0, image_grid_thw.shape[0] - 1)]
    gh, gw = grid[..., 1] // merge, grid[..., 2] // merge
    advance = jnp.where(is_img, jnp.where(run_end, jnp.maximum(gh, gw), 0), valid.astype(jnp.int32))
    start = jnp.cumsum(advance, axis=1) - advance
    slots = jnp.arange(length)
    k = slots - jax.lax.cummax(jnp.where(run_start, slots, -1), axis=1)
    offsets = jnp.stack([k // (gh * gw), (k // gw) % gh, k % gw])  # (frame, row, column)
    positions = start[None] + jnp.where(is_img[None], offsets, 0)
    positions = jnp.where(valid[None], positions, 0).astype(jnp.int32)
    next_position = jnp.max(jnp.where(valid[None], positions, -1), axis=(0, 2)) + 1
    return positions, next_position


def _concrete(*xs) -> bool:
    return not any(isinstance(x, jax.core.Tracer) for x in xs if x is not None)


class Qwen2VL(nn.Module):
    """Qwen2-VL for conditional generation. Params: `visual`, `model`, and `lm_head` unless tied."""

    config: Qwen2VLConfig
    dtype: jnp.dtype = jnp.float32  # compute dtype (bf16 for speed); params keep theirs
    # Every batch row holds the same cameras at the same sizes (as VLAProcessor makes them with
    # fixed camera sizes): the vision tower then attends row by row, B times cheaper, same result.
    vision_per_row: bool = False
    # Rematerialisation of the ViT blocks and decoder layers (remat.REMAT_POLICIES) and the attention
    # implementation (attention.ATTENTION_IMPLEMENTATIONS): the same params and numbers, other costs.
    remat: str = "none"
    attention: str = "xla"
    # Every image of the batch has the same size (t·h·w patches; fixed camera sizes all equal): each image
    # attends alone, images-per-row times less attention memory and compute again than `vision_per_row`.
    vision_per_image: bool = False
    lora: LoRAConfig | None = None  # LoRA on the LM's projections (models/lora.py); None or rank 0: none

    def setup(self):
        self.visual = VisionTower(self.config.vision_config, self.dtype, self.remat, self.attention)
        self.model = TextModel(self.config.text_config, self.dtype, self.remat, self.attention, self.lora)
        if not self.config.tie_word_embeddings:
            self.lm_head = nn.Dense(self.config.text_config.vocab_size, use_bias=False, dtype=self.dtype)

    def _check(self, input_ids, attention_mask, pixel_values, image_grid_thw):
        if input_ids.ndim != 2:
            raise ValueError(f"input_ids must be (batch, length), got shape {input_ids.shape}")
        if attention_mask is not None and attention_mask.shape != input_ids.shape:
            raise ValueError(f"attention_mask shape {attention_mask.shape} != input_ids shape {input_ids.shape}")
        if (pixel_values is None) != (image_grid_thw is None):
            raise ValueError("pixel_values and image_grid_thw must be given together")
        if not _concrete(input_ids, attention_mask, image_grid_thw):
            return  # values unknown under jit: checked when called eagerly
        ids = np.asarray(input_ids)
        valid = np.ones(ids.shape, bool) if attention_mask is None else np.asarray(attention_mask).astype(bool)
        n_tokens = int(((ids == self.config.image_token_id) & valid).sum())
        if image_grid_thw is None:
            if n_tokens:
                raise ValueError(f"input_ids hold {n_tokens} image tokens but no pixel_values were given")
            return
        grid = np.asarray(image_grid_thw)
        merge = self.config.vision_config.spatial_merge_size
        if grid.ndim != 2 or grid.shape[1] != 3 or (grid[:, 1:] % merge).any():
            raise ValueError(f"image_grid_thw must be (images, 3) with h, w divisible by {merge}, got {grid.tolist()}")
        if int(grid.prod(-1).sum()) != pixel_values.shape[0]:
            raise ValueError(f"image_grid_thw describes {int(grid.prod(-1).sum())} patches, "
                             f"pixel_values has {pixel_values.shape[0]}")
        if n_tokens * merge**2 != int(grid.prod(-1).sum()):
            raise ValueError(f"input_ids hold {n_tokens} image tokens, the images give "
                             f"{int(grid.prod(-1).sum()) // merge**2}")
        if self.vision_per_image and (grid.prod(-1) != grid[0].prod()).any():
            raise ValueError(f"vision_per_image needs images of one size; image_grid_thw {grid.tolist()} has "
                             "several (use vision_per_row, or give every camera the same processor.camera_sizes)")
        if self.vision_per_row:
            rows = ids.shape[0]
            per_row = grid.reshape(rows, -1, 3).prod(-1).sum(-1) if len(grid) % rows == 0 else None
            if per_row is None or (per_row != per_row[0]).any():
                raise ValueError(f"vision_per_row needs the same images in every row; image_grid_thw {grid.tolist()} "
                                 f"does not split into {rows} equal rows")

    def embed_inputs(
        self, input_ids: Int[Array, "B L"], attention_mask: Int[Array, "B L"] | Bool[Array, "B L"] | None = None,
        pixel_values: Float[Array, "P patch"] | None = None, image_grid_thw: Int[Array, "I 3"] | None = None,
    ) -> tuple[Float[Array, "B L D"], Int[Array, "3 B L"], Int[Array, " B"], Bool[Array, "B L"]]:
        """Token embeddings with image features scattered in; M-RoPE positions; next position; validity.

        Zero patches and zero grids (a prompt without images, as a processor without cameras makes
        them) mean no images: shapes are static, so this is decided at trace time."""
        if pixel_values is not None and image_grid_thw is not None \
                and pixel_values.shape[0] == 0 and image_grid_thw.shape[0] == 0:
            pixel_values = image_grid_thw = None
        self._check(input_ids, attention_mask, pixel_values, image_grid_thw)
        valid = jnp.ones(input_ids.shape, bool) if attention_mask is None else attention_mask.astype(bool)
        embeds = self.model.embed(input_ids)
        if pixel_values is not None:
            groups = image_grid_thw.shape[0] if self.vision_per_image else (
                input_ids.shape[0] if self.vision_per_row else 1)
            features = self.visual(pixel_values, image_grid_thw, groups).astype(embeds.dtype)
            is_img = input_ids == self.config.image_token_id
            # The k-th image token of the batch (row-major) takes the k-th image feature.
            order = jnp.cumsum(is_img.reshape(-1)) - 1
            scattered = features[jnp.clip(order, 0, features.shape[0] - 1)].reshape(embeds.shape)
            embeds = jnp.where(is_img[..., None], scattered, embeds)
        positions, next_position = mrope_positions(
            input_ids, valid, image_grid_thw, self.config.image_token_id, self.config.vision_config.spatial_merge_size)
        return embeds, positions, next_position, valid

    def _rope(self, positions):
        cfg = self.config.text_config
        return mrope_cos_sin(positions, cfg.head_dim, cfg.rope_theta, cfg.mrope_section)

    def __call__(
        self, input_ids: Int[Array, "B L"], attention_mask: Int[Array, "B L"] | Bool[Array, "B L"] | None = None,
        pixel_values: Float[Array, "P patch"] | None = None, image_grid_thw: Int[Array, "I 3"] | None = None,
    ) -> Float[Array, "B L D"]:
        """Last hidden state after the final norm, (B, L, hidden), compute dtype.

        Only positions with attention_mask=1 are meaningful: a padding slot attends to nothing
        (here zeros; in transformers whatever a fully masked softmax gives)."""
        embeds, positions, _, valid = self.embed_inputs(input_ids, attention_mask, pixel_values, image_grid_thw)
        cos, sin = self._rope(positions)
        hidden, _ = self.model(embeds, cos, sin, causal_padding_mask(valid, jnp.arange(input_ids.shape[1])))
        if self.is_initializing():
            self.head(hidden[:, :1])
        return hidden

    def head(self, hidden: Float[Array, "... D"]) -> Float[Array, "... V"]:
        """LM head (tied to the embedding when the config says so): hidden → logits (compute dtype)."""
        if self.config.tie_word_embeddings:
            return self.model.attend(hidden)
        return self.lm_head(hidden)

    def logits(self, input_ids, attention_mask=None, pixel_values=None, image_grid_thw=None) -> Float[Array, "B L V"]:
        """Same inputs as `__call__`; returns transformers' `logits`, (B, L, vocab)."""
        return self.head(self(input_ids, attention_mask, pixel_values, image_grid_thw))

    def prefill(self, input_ids, attention_mask=None, pixel_values=None, image_grid_thw=None, *, cache_size: int):
        """Run the prompt and fill a KV cache of `cache_size` >= L slots.

        Returns hidden (B, L, D), last-token logits (B, V), the cache, and each
        row's next M-RoPE position (B,) int32 for the first generated token.
        """
        batch, length = input_ids.shape
        if cache_size < length:
            raise ValueError(f"cache_size {cache_size} is smaller than the prompt length {length}")
        embeds, positions, next_position, valid = self.embed_inputs(
            input_ids, attention_mask, pixel_values, image_grid_thw)
        cache = KVCache.empty(self.config.text_config, batch, cache_size, self.dtype)
        # Slots past the prompt are filled by decoding; the causal mask hides them until then.
        cache = cache._replace(valid=jnp.pad(valid, ((0, 0), (0, cache_size - length)), constant_values=True))
        cos, sin = self._rope(positions)
        hidden, cache = self.model(embeds, cos, sin, causal_padding_mask(cache.valid, jnp.arange(length)), cache)
        return hidden, self.head(hidden[:, -1]), cache, next_position

    def decode(self, tokens: Int[Array, " B"], positions: Int[Array, " B"], cache: KVCache):
        """One decoding step: returns hidden (B, D), logits (B, V) and the cache with the new slot written."""
        embeds = self.model.embed(tokens[:, None])
        cos, sin = self._rope(jnp.broadcast_to(positions[None, :, None], (3, tokens.shape[0], 1)))
        mask = causal_padding_mask(cache.valid, cache.index[None])
        hidden, cache = self.model(embeds, cos, sin, mask, cache)
        return hidden[:, 0], self.head(hidden[:, 0]), cache


class GreedyOutput(NamedTuple):
    """tokens (B, N) int32, `pad_token_id` after a row's eos; num_tokens (B,) int32 including the eos;
    hidden (B, N, D): final-norm hidden state of each generated token when it was fed back (zeros for the
    last one, which never is — as in DexVLA, whose reasoning features are those fed tokens);
    prompt_hidden (B, L, D): the prompt's last hidden state."""

    tokens: Int[Array, "B N"]
    num_tokens: Int[Array, " B"]
    hidden: Float[Array, "B N D"]
    prompt_hidden: Float[Array, "B L D"]


def greedy_generate(model: Qwen2VL, params, input_ids, attention_mask, pixel_values=None, image_grid_thw=None, *,
                    max_new_tokens: int, eos_token_id: int | tuple[int, ...], pad_token_id: int) -> GreedyOutput:
    """Greedy decoding (transformers' `generate(do_sample=False)`) in one compiled `lax.while_loop`.

    `params` the VLM's tree, or the same as `InferenceParams` (`models.inference_layout`).
    Stops when every row has produced one of the eos tokens or after `max_new_tokens`
    (static: one compilation per value); the token ids are traced, so changing them does not recompile.
    """
    # Inputs are validated here, eagerly: inside the compiled loop bad ones would only give garbage.
    model.apply({}, input_ids, attention_mask, pixel_values, image_grid_thw, method=Qwen2VL._check)
    eos = jnp.asarray(eos_token_id if isinstance(eos_token_id, (tuple, list)) else (eos_token_id,), jnp.int32)
    return _greedy_generate(model, params, input_ids, attention_mask, pixel_values, image_grid_thw, eos,
                            jnp.int32(pad_token_id), max_new_tokens=max_new_tokens)


@functools.partial(jax.jit, static_argnames=("model", "max_new_tokens"))
def _greedy_generate(model, params, input_ids, attention_mask, pixel_values, image_grid_thw, eos, pad_token_id, *,
                     max_new_tokens):
    batch, length = input_ids.shape
    prompt_hidden, logits, cache, next_position = model.apply(
        {"params": flax_params(params)}, input_ids, attention_mask, pixel_values, image_grid_thw,
        cache_size=length + max_new_tokens, method=Qwen2VL.prefill)
    first = jnp.argmax(logits, axis=-1).astype(jnp.int32)
    tokens = jnp.full((batch, max_new_tokens), pad_token_id, jnp.int32).at[:, 0].set(first)
    hidden = jnp.zeros((batch, max_new_tokens, prompt_hidden.shape[-1]), prompt_hidden.dtype)
    done = jnp.isin(first, eos)
    num_tokens = jnp.ones((batch,), jnp.int32)

    def cond(state):
        n, _, _, done, _, _ = state
        return (n < max_new_tokens) & ~jnp.all(done)

    def body(state):
        n, tokens, hidden, done, num_tokens, cache = state
        h, logits, cache = model.apply({"params": flax_params(params)}, tokens[:, n - 1], next_position + n - 1, cache,
                                       method=Qwen2VL.decode)
        hidden = hidden.at[:, n - 1].set(h)
        new = jnp.where(done, pad_token_id, jnp.argmax(logits, axis=-1).astype(jnp.int32))
        tokens = tokens.at[:, n].set(new)
        num_tokens = num_tokens + (~done).astype(jnp.int32)
        return n + 1, tokens, hidden, done | jnp.isin(new, eos), num_tokens, cache

    _, tokens, hidden, _, num_tokens, _ = jax.lax.while_loop(
        cond, body, (jnp.int32(1), tokens, hidden, done, num_tokens, cache))
    return GreedyOutput(tokens, num_tokens, hidden, prompt_hidden)
