"""The one way a `PointVLAConfig` is made from its parts, and the one check of a mapping against a config dataclass.

    kwargs = dataclass_kwargs(ScaleDPConfig, section, "config.model.expert", exclude=("cond_dim",))
    config = build_pointvla_config(vlm, expert, options, where="DIR/config.json")

Three sources describe a policy: a training config's `model` section (`training/policy_setup.py`), a
DexVLA config.json with its tensors (`convert/dexvla.py`) and this project's checkpoint description
(`policy/checkpoint.py`). Each reads what is its own (token ids from a tokenizer, sizes from tensors,
JSON) and hands the parts here, where the expert's condition width follows the VLM and every key is
checked to be a field, with an error naming its source. `validate_config` runs `dataclass_kwargs` over
a config's sections before any work, so a bad key is reported the same way there and here.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from pointvla_jax.models.pointvla import PointVLAConfig
from pointvla_jax.models.qwen2_vl_config import Qwen2VLConfig
from pointvla_jax.models.scaledp import ScaleDPConfig

# The fields of PointVLAConfig besides its two sub-configs: fusion and loss options, token ids, dtypes.
OPTION_FIELDS = tuple(f.name for f in dataclasses.fields(PointVLAConfig) if f.name not in ("vlm", "expert"))


def dataclass_kwargs(cls: type, values: Mapping[str, Any], where: str, exclude: tuple[str, ...] = ()) -> dict:
    """`values` (a dict or an ml_collections ConfigDict) as keyword arguments of the dataclass `cls`.

    Lists become tuples (JSON and command lines give lists; configs stay hashable).
    Raises ValueError naming `where`, the unknown keys and the fields of `cls` that may be set:
    all but `exclude` (fields the caller derives, e.g. a width that follows another config).
    """
    values = values.to_dict() if hasattr(values, "to_dict") else dict(values)
    known = {f.name for f in dataclasses.fields(cls)} - set(exclude)
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"{where}: unknown keys {unknown}; {cls.__name__} has {sorted(known)}")
    return {key: tuple(value) if isinstance(value, list) else value for key, value in values.items()}


def scaledp_config_from_fields(fields: Mapping[str, Any], where: str, *, cond_dim: int | None = None) -> ScaleDPConfig:
    """A ScaleDPConfig of stored or configured fields; `cond_dim`, when given, fills the condition width
    the fields leave out (the VLM's hidden size)."""
    kwargs = dataclass_kwargs(ScaleDPConfig, fields, where)
    if cond_dim is not None:
        kwargs.setdefault("cond_dim", cond_dim)
    return ScaleDPConfig(**kwargs)


def build_pointvla_config(vlm: Qwen2VLConfig | Mapping[str, Any], expert: ScaleDPConfig | Mapping[str, Any],
                          options: Mapping[str, Any] | None = None, *, where: str) -> PointVLAConfig:
    """The PointVLAConfig of a VLM config, an expert config and the remaining options.

    Args:
      vlm: a Qwen2VLConfig, or a parsed config.json of one (Hugging Face's nested or flat flavour, or
        `dataclasses.asdict` of a Qwen2VLConfig; read by `Qwen2VLConfig.from_hf`).
      expert: a ScaleDPConfig, or its fields; without `cond_dim` the condition width is the VLM's
        hidden size (the fused condition is a VLM hidden state).
      options: fields of `OPTION_FIELDS` (using_film, llm_loss_weight, token ids, ...); absent ones keep
        PointVLAConfig's defaults.
      where: the source, named in errors (a config key, a checkpoint path).
    Raises:
      ValueError: a key that is not a field (named with `where`), or an expert whose condition width is
        not the VLM's.
    """
    if not isinstance(vlm, Qwen2VLConfig):
        vlm = Qwen2VLConfig.from_hf(vlm)
    if not isinstance(expert, ScaleDPConfig):
        expert = scaledp_config_from_fields(expert, f"{where} (expert)", cond_dim=vlm.text_config.hidden_size)
    kwargs = dataclass_kwargs(PointVLAConfig, options or {}, f"{where} (policy options)", exclude=("vlm", "expert"))
    return PointVLAConfig(vlm=vlm, expert=expert, **kwargs)
