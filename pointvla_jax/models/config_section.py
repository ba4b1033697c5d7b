"""The `model` section of a training config: its keys with their defaults, and its checks.

  model.vlm.text / .vision   fields of Qwen2VLTextConfig / Qwen2VLVisionConfig (vision's hidden_size is the LM's)
  model.expert               fields of ScaleDPConfig but `cond_dim` (the LM width)
  model.*                    fusion and loss options of PointVLAConfig
  model.remat                rematerialisation of the ViT blocks, LM layers and expert blocks: none, full, dots
  model.attention            attention implementation: xla (einsums) or dot_product_attention (jax.nn's)
  model.vision_per_image     each image attends alone in the ViT (all processor.camera_sizes equal)
  model.lora_rank / lora_alpha / lora_targets   LoRA on the LM's projections (models/lora.py); rank 0: none
"""

from __future__ import annotations

import ml_collections

from pointvla_jax.models.attention import check_attention_implementation
from pointvla_jax.models.config_builder import dataclass_kwargs, scaledp_config_from_fields
from pointvla_jax.models.lora import LM_PROJECTIONS, LoRAConfig
from pointvla_jax.models.qwen2_vl_config import Qwen2VLTextConfig, Qwen2VLVisionConfig
from pointvla_jax.models.remat import check_remat_policy
from pointvla_jax.models.scaledp import COMPUTE_DTYPES, ScaleDPConfig

# Sections whose keys are dataclass fields, checked against the dataclass itself (`model_dataclass_fields`).
DATACLASS_SECTIONS = ("text", "vision", "expert")


def get_model_config() -> ml_collections.ConfigDict:
    """The `model` section with its defaults (the sizes are empty: a config file sets them)."""
    return ml_collections.ConfigDict(dict(
        vlm=dict(text={}, vision={}, tie_word_embeddings=True), expert={}, using_film=True, llm_loss_weight=1.0,
        max_reasoning_tokens=16, vlm_dtype="float32", vision_per_row=False, vision_per_image=False, remat="none",
        attention="xla", lora_rank=0, lora_alpha=16.0, lora_targets=LM_PROJECTIONS))


def model_dataclass_fields(model: ml_collections.ConfigDict) -> tuple[dict, dict, dict]:
    """The fields a config's `model` section gives Qwen2VLTextConfig, Qwen2VLVisionConfig and ScaleDPConfig
    (model.vlm.text, .vlm.vision, .expert), each checked to name only fields of its dataclass; the vision
    tower's `hidden_size` and the expert's `cond_dim` are the LM width, never set."""
    return (dataclass_kwargs(Qwen2VLTextConfig, model.vlm.text, "config.model.vlm.text"),
            dataclass_kwargs(Qwen2VLVisionConfig, model.vlm.vision, "config.model.vlm.vision",
                             exclude=("hidden_size",)),
            dataclass_kwargs(ScaleDPConfig, model.expert, "config.model.expert", exclude=("cond_dim",)))


def validate_model_config(model: ml_collections.ConfigDict) -> None:
    """Raises ValueError naming the first bad key of a config's `model` section (its keys are checked
    against `get_model_config()` by the caller, with the other sections)."""
    _, _, expert_fields = model_dataclass_fields(model)
    try:  # ScaleDPConfig's own checks (heads dividing the width, inject/skip blocks inside the expert)
        scaledp_config_from_fields(expert_fields, "config.model.expert")
    except ValueError as error:
        raise ValueError(f"config.model.expert: {error}") from None
    expert = model.expert
    if expert.get("horizon", 1) < 1:
        raise ValueError(f"config.model.expert.horizon={expert.horizon}: must be >= 1 (the action chunk length)")
    check_remat_policy(model.remat, "config.model.remat")
    try:
        LoRAConfig(model.lora_rank, model.lora_alpha, tuple(model.lora_targets))
    except ValueError as error:
        raise ValueError(f"config.model.{error}") from None
    check_attention_implementation(model.attention, "config.model.attention")
    for key, dtype in (("config.model.vlm_dtype", model.vlm_dtype),
                       ("config.model.expert.dtype", expert.get("dtype", "float32"))):
        if dtype not in COMPUTE_DTYPES:
            raise ValueError(f"{key}={dtype!r}: expected one of {COMPUTE_DTYPES}")
