"""From a training config to the policy, its processor, its initial parameters and its freeze labels.

Config sections read here (see `configs/tiny.py` for every key):
  model.vlm / model.expert   sizes of a from-scratch Qwen2-VL and ScaleDP
  model.*                    fusion and loss options of `PointVLAConfig`
  processor.*                tokenizer directory, camera sizes, sequence length
  init_checkpoint            a `save_pointvla` directory (converted DexVLA or an export) to start from;
                             its VLM and expert sizes win, `model.expert.inject_blocks` / `point_dim`
                             add (or keep) the point branch, `model.expert.point_input` what it reads
  freeze                     "pointvla" (the paper's), "none", or a ConfigDict of frozen / trainable globs
  model.lora_*               LoRA on the LM (models/lora.py): an init_checkpoint gets fresh adapters
"""

from __future__ import annotations

import dataclasses
import logging
import os

import jax
import ml_collections

from pointvla_jax.data.processor import VLAProcessor
from pointvla_jax.models.config_builder import OPTION_FIELDS, build_pointvla_config
from pointvla_jax.models.config_section import model_dataclass_fields
from pointvla_jax.models.lora import reconcile_lora
from pointvla_jax.models.parameters import reconcile_injector
from pointvla_jax.models.pointvla import PointVLA, PointVLAConfig, init_pointvla
from pointvla_jax.models.qwen2_vl_config import Qwen2VLConfig, Qwen2VLTextConfig, Qwen2VLVisionConfig
from pointvla_jax.models.tokens import EOS_TOKEN, VISION_TOKEN_FIELDS
from pointvla_jax.policy.checkpoint import load_pointvla
from pointvla_jax.policy.export import spec_from_config
from pointvla_jax.training.optimizer import freeze_labels, pointvla_freeze_labels

logger = logging.getLogger(__name__)


def ensure_processor_dir(config: ml_collections.ConfigDict, workdir: str, texts) -> str:
    """The tokenizer directory: `processor.path`, or a tiny tokenizer trained on `texts` into workdir/processor."""
    if config.processor.path:
        return config.processor.path
    from pointvla_jax.data.tokenizer import build_tiny_processor_dir

    path = os.path.join(workdir, "processor")
    if not os.path.isfile(os.path.join(path, "tokenizer_config.json")) and jax.process_index() == 0:
        build_tiny_processor_dir(path, texts, vocab_size=config.processor.tiny_vocab_size)
    return path


def make_processor(config: ml_collections.ConfigDict, path: str) -> VLAProcessor:
    """The processor of the config's `processor` section, the one its export's `Policy` rebuilds; training pads
    each batch to the smallest of `processor.length_buckets` that fits (the policy pads to max_length)."""
    spec = spec_from_config(config, injects_points=False)
    return VLAProcessor(path, spec.cameras, max_length=spec.max_length, pad_to_max_length=True,
                        length_buckets=config.processor.length_buckets)


def policy_config(config: ml_collections.ConfigDict, processor: VLAProcessor) -> PointVLAConfig:
    """A from-scratch PointVLAConfig: VLM sizes from model.vlm, token ids and vocabulary from the tokenizer."""
    tokenizer = processor.tokenizer
    text, vision, expert = model_dataclass_fields(config.model)
    text.setdefault("vocab_size", len(tokenizer))
    text_config = Qwen2VLTextConfig(**text)
    ids = {name: tokenizer.convert_tokens_to_ids(token) for name, token in VISION_TOKEN_FIELDS.items()}
    vlm = Qwen2VLConfig(text_config=text_config,
                        vision_config=Qwen2VLVisionConfig(**vision, hidden_size=text_config.hidden_size),
                        tie_word_embeddings=config.model.vlm.tie_word_embeddings, **ids)
    options = dict(policy_options(config), eos_token_id=tokenizer.convert_tokens_to_ids(EOS_TOKEN),
                   pad_token_id=processor.pad_token_id)
    return build_pointvla_config(vlm, expert, options, where="config.model")


def policy_options(config: ml_collections.ConfigDict) -> dict:
    """The PointVLAConfig options (fusion, loss, dtypes) a config's `model` section sets."""
    return {name: config.model[name] for name in OPTION_FIELDS if name in config.model}


def initial_policy(config: ml_collections.ConfigDict, processor: VLAProcessor, rng: jax.Array
                   ) -> tuple[PointVLA, dict]:
    """The policy and float32 params to train from: random, or `init_checkpoint` (+ a fresh injector)."""
    if not config.init_checkpoint:
        policy_cfg = policy_config(config, processor)
        # Compiled: eager init runs op by op and takes many times longer.
        return PointVLA(policy_cfg), jax.jit(init_pointvla, static_argnums=0)(policy_cfg, rng)
    loaded, params = load_pointvla(config.init_checkpoint)
    want = config.model.expert
    wanted_prediction = want.get("prediction_type", "epsilon")
    if wanted_prediction != loaded.config.expert.prediction_type:
        # The pre-trained expert's output means one thing; training it as another would be silently wrong.
        raise ValueError(f"{config.init_checkpoint}'s expert predicts {loaded.config.expert.prediction_type!r}, "
                         f"config.model.expert.prediction_type is {wanted_prediction!r}: set "
                         f"--config.model.expert.prediction_type={loaded.config.expert.prediction_type}")
    # What the point encoder reads is the run's choice (the equal-capacity control's "constant"); a config
    # without the key keeps the checkpoint's.
    expert = dataclasses.replace(loaded.config.expert, inject_blocks=tuple(want.inject_blocks),
                                 point_dim=want.point_dim, dtype=want.get("dtype", "float32"),
                                 point_input=want.get("point_input", loaded.config.expert.point_input))
    has_injector = "injector" in params["expert"]
    if has_injector and loaded.config.expert.inject_blocks != expert.inject_blocks:
        raise ValueError(f"{config.init_checkpoint} injects into blocks {loaded.config.expert.inject_blocks}, "
                         f"config.model.expert.inject_blocks is {expert.inject_blocks}")
    params = dict(params, expert=reconcile_injector(expert, params["expert"], rng, source=config.init_checkpoint))
    policy_cfg = dataclasses.replace(loaded.config, expert=expert, **policy_options(config))
    # Fresh adapters (B = 0: the loaded policy's numbers) for a LoRA config, or a LoRA checkpoint's merged in.
    params["vlm"] = reconcile_lora(params["vlm"], policy_cfg.lora, jax.random.fold_in(rng, 1),
                                   merge_scale=loaded.config.lora)
    logger.info("initialised from %s (injector %s)", config.init_checkpoint,
                "kept" if has_injector else ("fresh" if expert.inject_blocks else "none"))
    return PointVLA(policy_cfg), params


def make_freeze_labels(config: ml_collections.ConfigDict, params) -> dict:
    freeze = config.freeze
    if freeze == "pointvla":
        return pointvla_freeze_labels(params, expert_prefix="expert")
    if freeze == "none":
        return freeze_labels(params)
    if isinstance(freeze, ml_collections.ConfigDict):
        return freeze_labels(params, frozen=tuple(freeze.get("frozen", ())),
                             trainable=tuple(freeze.get("trainable", ())))
    raise ValueError(f"config.freeze must be 'pointvla', 'none' or {{frozen: [...], trainable: [...]}}, got {freeze!r}")
