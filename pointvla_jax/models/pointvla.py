"""The PointVLA policy: Qwen2-VL → DexVLA's FiLM fusion → ScaleDP expert (with the point injector).

Params are one tree `{"vlm": Qwen2VL params, "fusion": DexVLAFusion params, "expert": ScaleDP params}`,
so `training.optimizer.pointvla_freeze_labels(params, expert_prefix="expert")` freezes the vanilla
expert while the VLM, the fusion and the injector train.

Training (`pointvla_loss`): the VLM reads the prompt and the teacher-forced answer, the
fusion splits them by the label mask, and the loss is DexVLA's ε-MSE masked by `is_pad`
plus `llm_loss_weight` x the LM cross-entropy on the answer, its LM head applied at the labelled
positions only (`labelled_cross_entropy_sum`); `pointvla_loss_terms` returns both as (sum, count) so the
train step averages over the global batch. Inference (`sample_actions`):
optionally greedy-decode the reasoning first (KV cache, one while_loop), fuse the prompt
and the fed-back reasoning tokens as DexVLA's `evaluate` does, then one compiled DDIM loop.

A batch is a dict of arrays:
  input_ids, attention_mask (B, L) int (left-padded); pixel_values (P, 1176) f32; image_grid_thw (I, 3) int;
  labels (B, L) int, -100 outside the answer (training; optional at inference);
  state (B, state_dim) f32; actions (B, horizon, action_dim) f32 and is_pad (B, horizon) bool (training);
  points (B, N, point_dim) f32 and points_mask (B, N) bool (optional, when the expert injects points).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from pointvla_jax.core.diffusion import (
    Scheduler,
    check_prediction_type,
    masked_epsilon_sse,
    training_draws,
    training_target,
)
from pointvla_jax.core.losses import LossTerm, term_mean, weighted_means
from pointvla_jax.models.attention import check_attention_implementation
from pointvla_jax.models.fusion import DexVLAFusion, generation_masks, prompt_reasoning_masks
from pointvla_jax.models.inference_layout import flax_params
from pointvla_jax.models.lora import LM_PROJECTIONS, LoRAConfig
from pointvla_jax.models.qwen2_vl import Qwen2VL, greedy_generate
from pointvla_jax.models.qwen2_vl_config import Qwen2VLConfig
from pointvla_jax.models.remat import check_remat_policy
from pointvla_jax.models.sampling import RealtimeChunking, expert_scheduler, sample_action_chunk
from pointvla_jax.models.scaledp import ScaleDP, ScaleDPConfig
from pointvla_jax.models.tokens import IGNORE_INDEX, QWEN2_VL_EOS_TOKEN_ID, QWEN2_VL_PAD_TOKEN_ID


@dataclasses.dataclass(frozen=True)
class PointVLAConfig:
    vlm: Qwen2VLConfig
    expert: ScaleDPConfig
    using_film: bool = True
    llm_loss_weight: float = 1.0
    max_reasoning_tokens: int = 256  # DexVLA's `evaluate` generates up to 256 (`max_new_tokens=256`)
    eos_token_id: int = QWEN2_VL_EOS_TOKEN_ID  # <|im_end|>
    pad_token_id: int = QWEN2_VL_PAD_TOKEN_ID  # <|endoftext|>
    vlm_dtype: str = "float32"
    vision_per_row: bool = False  # see Qwen2VL.vision_per_row
    vision_per_image: bool = False  # see Qwen2VL.vision_per_image
    remat: str = "none"  # of the ViT blocks, LM layers and expert blocks: models.remat.REMAT_POLICIES
    attention: str = "xla"  # of the ViT, the LM and the expert: models.attention.ATTENTION_IMPLEMENTATIONS
    # LoRA on the LM's projections (models/lora.py): rank 0 = none; the update is (alpha / rank) · x A B.
    lora_rank: int = 0
    lora_alpha: float = 16.0
    lora_targets: tuple[str, ...] = LM_PROJECTIONS

    def __post_init__(self):
        object.__setattr__(self, "lora_targets", tuple(self.lora_targets))
        self.lora  # noqa: B018  (LoRAConfig checks rank, alpha and targets)
        check_remat_policy(self.remat, "PointVLAConfig.remat")
        check_attention_implementation(self.attention, "PointVLAConfig.attention")
        if self.expert.cond_dim != self.vlm.text_config.hidden_size:
            raise ValueError(f"expert cond_dim {self.expert.cond_dim} must equal the VLM width "
                             f"{self.vlm.text_config.hidden_size}")

    @property
    def lora(self) -> LoRAConfig:
        return LoRAConfig(self.lora_rank, self.lora_alpha, self.lora_targets)

    @property
    def vlm_module(self) -> Qwen2VL:
        return Qwen2VL(self.vlm, jnp.dtype(self.vlm_dtype), self.vision_per_row, self.remat, self.attention,
                       self.vision_per_image, self.lora if self.lora_rank else None)


class PointVLA(nn.Module):
    config: PointVLAConfig

    def setup(self):
        cfg = self.config
        self.vlm = cfg.vlm_module
        self.fusion = DexVLAFusion(cfg.vlm.text_config.hidden_size, cfg.using_film)
        self.expert = ScaleDP(cfg.expert, cfg.remat, cfg.attention)

    # The condition: read by the training forward (`__call__`) and by `fused_condition` at inference.
    # Neither touches the expert, so they run with the {"vlm", "fusion"} subtrees alone.
    def fuse(self, hidden: Float[Array, "B L D"], prompt_mask: Bool[Array, "B L"],
             reasoning_mask: Bool[Array, "B L"]) -> Float[Array, "B D"]:
        """DexVLA's fused condition (B, D) float32 of VLM hidden states split into prompt and reasoning."""
        return self.fusion(hidden, prompt_mask, reasoning_mask).astype(jnp.float32)

    def condition(self, input_ids: Int[Array, "B L"], attention_mask: Int[Array, "B L"],
                  pixel_values: Float[Array, "P C"], image_grid_thw: Int[Array, "I 3"],
                  labels: Int[Array, "B L"] | None) -> tuple[Float[Array, "B D"], Float[Array, "B L V"]]:
        """The fused condition (B, D) float32 and the LM logits (B, L, V) of a teacher-forced sequence.

        `labels` mark the answer (reasoning) tokens; None: the whole sequence is the prompt (no reasoning,
        whose projector then sees a zero mean).
        """
        cond, hidden = self.condition_hidden(input_ids, attention_mask, pixel_values, image_grid_thw, labels)
        return cond, self.lm_head(hidden)

    def condition_hidden(self, input_ids: Int[Array, "B L"], attention_mask: Int[Array, "B L"],
                         pixel_values: Float[Array, "P C"], image_grid_thw: Int[Array, "I 3"],
                         labels: Int[Array, "B L"] | None) -> tuple[Float[Array, "B D"], Float[Array, "B L D"]]:
        """`condition` with the VLM's last hidden state (B, L, D) (compute dtype) in place of the logits."""
        hidden = self.vlm(input_ids, attention_mask, pixel_values, image_grid_thw)
        if labels is None:
            prompt, reasoning = attention_mask.astype(bool), jnp.zeros(attention_mask.shape, bool)
        else:
            prompt, reasoning = prompt_reasoning_masks(labels, attention_mask)
        return self.fuse(hidden, prompt, reasoning), hidden

    def lm_head(self, hidden: Float[Array, "... D"]) -> Float[Array, "... V"]:
        """The VLM's LM head (tied to the embedding at Qwen2-VL-2B): hidden states → logits (compute dtype)."""
        return self.vlm.head(hidden)

    def training_forward(self, input_ids, attention_mask, pixel_values, image_grid_thw, labels,
                         noisy_actions: Float[Array, "B T A"], timesteps: Int[Array, " B"],
                         state: Float[Array, "B S"], points: Float[Array, "B N C"] | None = None,
                         points_mask: Bool[Array, "B N"] | None = None):
        """ε̂ (B, T, A) float32 and the VLM's last hidden state (B, L, D): `__call__` before the LM head, which
        the training loss applies at the labelled positions only (`labelled_cross_entropy_sum`)."""
        cond, hidden = self.condition_hidden(input_ids, attention_mask, pixel_values, image_grid_thw, labels)
        return self.expert(noisy_actions, timesteps, cond, state, points, points_mask), hidden

    def __call__(self, input_ids, attention_mask, pixel_values, image_grid_thw, labels,
                 noisy_actions: Float[Array, "B T A"], timesteps: Int[Array, " B"], state: Float[Array, "B S"],
                 points: Float[Array, "B N C"] | None = None, points_mask: Bool[Array, "B N"] | None = None):
        """ε̂ (B, T, A) float32 and the LM logits (B, L, V) of every position."""
        prediction, hidden = self.training_forward(input_ids, attention_mask, pixel_values, image_grid_thw, labels,
                                                   noisy_actions, timesteps, state, points, points_mask)
        return prediction, self.lm_head(hidden)


def init_pointvla(config: PointVLAConfig, rng: jax.Array) -> dict:
    """Random params of the whole policy (float32), from minimal dummy inputs."""
    vcfg, ecfg = config.vlm.vision_config, config.expert
    side = 2 * vcfg.spatial_merge_size
    ids = jnp.full((1, side * side // vcfg.spatial_merge_size**2 + 1), config.vlm.image_token_id, jnp.int32)
    labels = jnp.full(ids.shape, IGNORE_INDEX, jnp.int32)
    points = jnp.zeros((1, 4, ecfg.point_dim), jnp.float32) if ecfg.inject_blocks else None
    variables = PointVLA(config).init(
        rng, ids.at[0, -1].set(0), jnp.ones(ids.shape, jnp.int32), jnp.zeros((side * side, vcfg.patch_dim)),
        jnp.array([[1, side, side]], jnp.int32), labels, jnp.zeros((1, ecfg.horizon, ecfg.action_dim)),
        jnp.zeros((1,), jnp.int32), jnp.zeros((1, ecfg.state_dim)), points)
    return variables["params"]


def lm_cross_entropy_sum(logits: Float[Array, "B L V"], labels: Int[Array, "B L"]
                         ) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """(sum, count) float32: the next-token cross-entropy summed over the labelled targets, and their number."""
    logits, targets = logits[:, :-1].astype(jnp.float32), labels[:, 1:]
    valid = targets != IGNORE_INDEX
    log_probs = jax.nn.log_softmax(logits, axis=-1)
    picked = jnp.take_along_axis(log_probs, jnp.where(valid, targets, 0)[..., None], axis=-1)[..., 0]
    return -jnp.sum(jnp.where(valid, picked, 0.0)), valid.sum().astype(jnp.float32)


# Positions per row of one chunk of `labelled_cross_entropy_sum`: at Qwen2-VL's 151936 tokens a chunk's float32
# logits take 8 x 64 x 151936 x 4 B = 0.29 GiB at batch 8, against 1.7 GiB for a whole 384-token sequence.
LM_LOSS_CHUNK = 64


def labelled_cross_entropy_sum(head: Callable[[Array], Array], hidden: Float[Array, "B L D"],
                               labels: Int[Array, "B L"], chunk: int = LM_LOSS_CHUNK
                               ) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """`lm_cross_entropy_sum(head(hidden), labels)`, with the LM head applied at the labelled targets only.

    The full-vocabulary logits of every position (B x L x V float32, most of them prompt and image tokens
    that no label reads) are the largest activation of the training step. Here each row's labelled
    positions move to its front (a stable sort, so in order), and the head runs on `chunk` positions of
    every row at a time in a scan that skips chunks without a label and recomputes a chunk's logits in the
    backward pass (`jax.checkpoint`): one chunk's logits are live at a time, and the head's work follows
    the labelled tokens, not the sequence length. Each target's log-probability is computed as before;
    only the order of the sum differs (float32 rounding).

    head: (B, c, D) → (B, c, V) logits in any float dtype; hidden: (B, L, D), the position before each target;
    labels: (B, L) int, IGNORE_INDEX outside the answer. Returns float32 (sum, count) as `lm_cross_entropy_sum`.
    """
    hidden, targets = hidden[:, :-1], labels[:, 1:]
    valid = targets != IGNORE_INDEX
    rows, positions = targets.shape
    order = jnp.argsort(~valid, axis=1, stable=True)  # each row's labelled positions first, in order
    hidden = jnp.take_along_axis(hidden, order[..., None], axis=1)
    targets, mask = jnp.take_along_axis(targets, order, axis=1), jnp.take_along_axis(valid, order, axis=1)
    chunks = -(-positions // chunk)
    pad = chunks * chunk - positions
    hidden = jnp.pad(hidden, ((0, 0), (0, pad), (0, 0)))
    targets, mask = jnp.pad(targets, ((0, 0), (0, pad))), jnp.pad(mask, ((0, 0), (0, pad)))
    # (chunks, B, chunk, ...): the scan's leading axis; the batch axis stays where a mesh shards it.
    per_chunk = lambda x: jnp.swapaxes(x.reshape(rows, chunks, chunk, *x.shape[2:]), 0, 1)  # noqa: E731

    def chunk_total(h, t, m):
        log_probs = jax.nn.log_softmax(head(h).astype(jnp.float32), axis=-1)
        picked = jnp.take_along_axis(log_probs, jnp.where(m, t, 0)[..., None], axis=-1)[..., 0]
        return -jnp.sum(jnp.where(m, picked, 0.0))

    # Nothing of a chunk is saved for the backward pass (its logits are recomputed there), whatever config.remat
    # says of the blocks; the explicit policy also tells this checkpoint from theirs in a traced program.
    @functools.partial(jax.checkpoint, policy=jax.checkpoint_policies.nothing_saveable)
    def labelled_chunk_total(h, t, m):
        return jax.lax.cond(jnp.any(m), chunk_total, lambda *_: jnp.zeros((), jnp.float32), h, t, m)

    def step(total, xs):
        return total + labelled_chunk_total(*xs), None

    total, _ = jax.lax.scan(step, jnp.zeros((), jnp.float32), (per_chunk(hidden), per_chunk(targets), per_chunk(mask)))
    return total, valid.sum().astype(jnp.float32)


def lm_cross_entropy(logits: Float[Array, "B L V"], labels: Int[Array, "B L"]) -> Float[Array, ""]:
    """Next-token cross-entropy averaged over the labelled targets (torch's CrossEntropyLoss, ignore -100)."""
    return term_mean(*lm_cross_entropy_sum(logits, labels))


def _loss_terms(model: PointVLA, params, batch: dict, noise: Float[Array, "B T A"], timesteps: Int[Array, " B"],
                scheduler: Scheduler) -> dict[str, LossTerm]:
    check_prediction_type(scheduler, model.config.expert.prediction_type)
    noisy = scheduler.add_noise(batch["actions"], noise, timesteps)
    prediction, hidden = model.apply({"params": params}, batch["input_ids"], batch["attention_mask"],
                                     batch["pixel_values"], batch["image_grid_thw"], batch["labels"], noisy, timesteps,
                                     batch["state"], batch.get("points"), batch.get("points_mask"),
                                     method=PointVLA.training_forward)
    head = lambda h: model.apply({"params": params}, h, method=PointVLA.lm_head)  # noqa: E731
    target = training_target(scheduler, batch["actions"], noise, timesteps)
    return {"action_loss": LossTerm(*masked_epsilon_sse(prediction, target, batch["is_pad"])),
            "llm_loss": LossTerm(*labelled_cross_entropy_sum(head, hidden, batch["labels"]),
                                 model.config.llm_loss_weight)}


def pointvla_loss_terms(model: PointVLA, params, batch: dict, row_keys: Array,
                        scheduler: Scheduler | None = None) -> dict[str, LossTerm]:
    """The training objective as (sum, count) terms: `action_loss` (ε-MSE masked by is_pad, over B·T·A elements as
    DexVLA; the target is the clean chunk or v instead for an expert of that `prediction_type`) and `llm_loss`
    (cross-entropy over the labelled answer tokens, weight `llm_loss_weight`).

    Row b's noise and timestep come from its own key `row_keys[b]` ((B, 2) uint32, `diffusion.training_draws`).
    The train step divides the totals, added over the global batch, by the global counts (`losses.LossTerm`).
    """
    scheduler = scheduler or expert_scheduler(model.config.expert)
    horizon, action_dim = batch["actions"].shape[1:]
    noise, timesteps = training_draws(row_keys, horizon, action_dim, scheduler.num_train_timesteps)
    return _loss_terms(model, params, batch, noise, timesteps, scheduler)


def pointvla_loss(model: PointVLA, params, rng: jax.Array, batch: dict, scheduler: Scheduler | None = None):
    """(loss, metrics) of one batch: ε-MSE masked by is_pad + llm_loss_weight x LM cross-entropy on the answer.

    Timesteps are uniform over the train schedule and the noise standard normal, as DexVLA's ScaleDP;
    a batch may carry its own `noise` (B, T, A) f32 and `timesteps` (B,) int32 instead (rng unused then).
    Training runs `pointvla_loss_terms` instead, whose means are over the global batch.
    """
    scheduler = scheduler or expert_scheduler(model.config.expert)
    actions = batch["actions"]
    if "noise" in batch:
        noise, timesteps = batch["noise"], batch["timesteps"]
    else:
        noise_rng, t_rng = jax.random.split(rng)
        noise = jax.random.normal(noise_rng, actions.shape, jnp.float32)
        timesteps = jax.random.randint(t_rng, (actions.shape[0],), 0, scheduler.num_train_timesteps)
    loss, means = weighted_means(_loss_terms(model, params, batch, noise, timesteps, scheduler))
    return loss, {"loss": loss, **means}


class PolicyOutput(NamedTuple):
    """actions (B, horizon, action_dim) f32; reasoning (B, N) int32 token ids (pad after eos) and
    num_reasoning_tokens (B,) int32 when reasoning was generated, else None."""

    actions: Float[Array, "B T A"]
    reasoning: Int[Array, "B N"] | None
    num_reasoning_tokens: Int[Array, " B"] | None


def _condition_config(config: PointVLAConfig) -> PointVLAConfig:
    # The condition does not depend on the expert: one key (and compilation) for every expert variant.
    return dataclasses.replace(config, expert=dataclasses.replace(config.expert, inject_blocks=(), skip_blocks=()),
                               llm_loss_weight=0.0)


@functools.lru_cache(maxsize=16)
def _condition_functions(config: PointVLAConfig):
    """Jitted (fuse, teacher_forced) of `PointVLA(config)` over {"vlm", "fusion"} params."""
    model = PointVLA(config)

    @jax.jit
    def fuse(params, hidden, prompt_mask, reasoning_mask):
        return model.apply({"params": flax_params(params)}, hidden, prompt_mask, reasoning_mask,
                           method=PointVLA.fuse)

    @jax.jit
    def teacher_forced(params, ids, mask, pixels, grid, labels):
        cond, _ = model.apply({"params": flax_params(params)}, ids, mask, pixels, grid, labels,
                              method=PointVLA.condition)
        return cond  # the logits are dead code: XLA drops the LM head

    return fuse, teacher_forced


def fused_condition(model: PointVLA, params, batch: dict, *, reasoning: bool = True,
                    max_new_tokens: int | None = None):
    """The expert's condition of each row: (cond (B, D) f32, reasoning tokens (B, N) int32 or None,
    num_reasoning_tokens (B,) int32 or None).

    With `reasoning=False` the condition comes from the batch as given: its `labels` (if any)
    mark a teacher-forced answer, otherwise the whole sequence is the prompt. It depends on the
    VLM and the fusion only, so one condition serves every variant of the expert. Each of `params`'
    subtrees may be `InferenceParams` (`models.inference_layout`), as `Policy.inference_params` holds.
    """
    cfg = model.config
    fuse, teacher_forced = _condition_functions(_condition_config(cfg))
    condition_params = {"vlm": params["vlm"], "fusion": params["fusion"]}
    ids, mask = batch["input_ids"], batch["attention_mask"]
    if not reasoning:
        return teacher_forced(condition_params, ids, mask, batch["pixel_values"], batch["image_grid_thw"],
                              batch.get("labels")), None, None
    steps = max_new_tokens or cfg.max_reasoning_tokens
    out = greedy_generate(cfg.vlm_module, params["vlm"], ids, mask, batch["pixel_values"], batch["image_grid_thw"],
                          max_new_tokens=steps, eos_token_id=cfg.eos_token_id, pad_token_id=cfg.pad_token_id)
    hidden = jnp.concatenate([out.prompt_hidden, out.hidden], axis=1)
    return fuse(condition_params, hidden, *generation_masks(mask, out.num_tokens, steps)), out.tokens, out.num_tokens


def sample_actions(model: PointVLA, params, rng: jax.Array, batch: dict, *, reasoning: bool = True,
                   scheduler: Scheduler | None = None, max_new_tokens: int | None = None,
                   realtime: RealtimeChunking | None = None) -> PolicyOutput:
    """An action chunk per row: (optionally) generate the reasoning, fuse, then denoise with DDIM.

    `reasoning` as in `fused_condition`; `realtime` (network units) guides the chunk toward the previous
    one's remainder (`models.sampling.RealtimeChunking`), None samples as before.
    """
    cond, tokens, num_tokens = fused_condition(model, params, batch, reasoning=reasoning,
                                               max_new_tokens=max_new_tokens)
    actions = sample_action_chunk(model.config.expert, params["expert"], rng, cond, batch["state"],
                                  batch.get("points"), batch.get("points_mask"), scheduler=scheduler,
                                  realtime=realtime)
    return PolicyOutput(actions, tokens, num_tokens)
