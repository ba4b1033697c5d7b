"""The export at the end of training: params only (frozen parts included, no optimizer), optionally bfloat16,
in the policy package's export format (`pointvla_jax.policy.export`), with the preprocessing of `config`.

A policy trained with LoRA is exported merged by default (kernel + (alpha / rank) · A B, the base model's
structure: any consumer of a plain policy reads it); `config.export.merge_lora=False` keeps the adapters apart
(the export's config.json then records the LoRA options, and `load_pointvla` rebuilds the adapted model).
config.json's `param_dtypes` records what each part (vlm, fusion, expert) is stored in, trained and frozen
leaves apart.
"""

from __future__ import annotations

import dataclasses

import ml_collections

from pointvla_jax.models.lora import drop_lora, merge_lora
from pointvla_jax.models.pointvla import PointVLA
from pointvla_jax.policy.export import cast_params, spec_from_config, write_export
from pointvla_jax.training.optimizer import dtypes_by_part
from pointvla_jax.training.policy_setup import make_freeze_labels


def merged_policy(policy: PointVLA, params: dict) -> tuple[PointVLA, dict]:
    """The policy with its LoRA adapters merged into the LM kernels (unchanged without LoRA)."""
    if not policy.config.lora_rank:
        return policy, params
    merged = dict(params, vlm=merge_lora(params["vlm"], policy.config.lora))
    return PointVLA(dataclasses.replace(policy.config, lora_rank=0)), merged


def export_policy(directory: str, policy, params, statistics: dict, processor_dir: str, dtype: str = "float32", *,
                  config: ml_collections.ConfigDict, overwrite: bool = False, **metadata) -> str:
    """Writes an export of `params` (cast to `dtype`: "float32" or "bfloat16") that `Policy.load` reads alone;
    an existing export is replaced only with `overwrite`. LoRA adapters are merged unless
    `config.export.merge_lora` is False."""
    spec = spec_from_config(config, bool(policy.config.expert.inject_blocks))
    labels = make_freeze_labels(config, params)
    if config.export.get("merge_lora", True) and policy.config.lora_rank:
        policy, params = merged_policy(policy, params)
        labels = drop_lora(labels)
    params = cast_params(params, dtype)
    return write_export(directory, policy, params, statistics, processor_dir, spec, dtype, overwrite,
                        param_dtypes=dtypes_by_part(params, labels), **metadata)
