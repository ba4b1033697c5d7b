"""A whole DexVLA checkpoint directory (VLM + fusion + ScaleDP policy head) → `PointVLA` + params.

    python -m pointvla_jax.convert dexvla --checkpoint DEXVLA_DIR --out OUT_DIR [--inject-blocks 11,12,13,14,15]

writes the converted params (orbax) and a config.json in the project's checkpoint format
(`pointvla_jax.policy.checkpoint`), from which `load_pointvla(OUT_DIR)` rebuilds the model.
The point injector is not in DexVLA checkpoints: with `inject_blocks`
it starts fresh, zero-initialised, so the converted policy computes what DexVLA did.
The diffusion schedule's length comes from `policy_head_config.num_train_timesteps` (100 when absent).
"""

from __future__ import annotations

import json
from pathlib import Path

from pointvla_jax.convert.fusion import fusion_params_from_torch
from pointvla_jax.convert.qwen2_vl import DEXVLA_EXTRA_PREFIXES, qwen2_vl_params_from_torch
from pointvla_jax.convert.scaledp import scaledp_config_from_torch, scaledp_params_from_torch
from pointvla_jax.convert.torch_io import CheckpointError, load_state_dict
from pointvla_jax.models.config_builder import build_pointvla_config
from pointvla_jax.models.pointvla import PointVLA
from pointvla_jax.models.qwen2_vl_config import Qwen2VLConfig
from pointvla_jax.models.tokens import QWEN2_VL_EOS_TOKEN_ID, QWEN2_VL_PAD_TOKEN_ID

_POLICY_PREFIX = "policy_head."


def _token_id(cfg: dict, name: str, default: int) -> int:
    value = cfg.get(name, (cfg.get("text_config") or {}).get(name))
    if isinstance(value, list):
        value = value[0]
    return default if value is None else int(value)


def _train_timesteps(head_config: dict, where: Path) -> int:
    """The length of the diffusion schedule DexVLA's head was trained on: `policy_head_config.num_train_timesteps`
    (DexVLA's `ScaleDPPolicyConfig` default, 100, when the config leaves it out). A value that is not an integer
    at least as large as the head's `num_inference_timesteps` (10 by default; DDIM strides the training schedule
    by their ratio) is refused rather than sampled with a schedule DexVLA never used."""
    value = head_config.get("num_train_timesteps", 100)
    inference_steps = head_config.get("num_inference_timesteps", 10)
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int) or not isinstance(inference_steps, int) \
            or value < max(inference_steps, 1):
        raise CheckpointError(f"{where}: policy_head_config.num_train_timesteps={value!r} cannot be honoured: "
                              f"it must be an integer >= num_inference_timesteps={inference_steps!r}")
    return value


def load_dexvla(path: str | Path, *, inject_blocks: tuple[int, ...] = (), point_dim: int = 3,
                num_heads: int | None = None, injector_seed: int = 0) -> tuple[PointVLA, dict]:
    """`policy, params = load_dexvla(dir)`: config.json + safetensors of DexVLA's
    `Qwen2VLForConditionalGenerationForVLA`."""
    path = Path(path)
    if not (path / "config.json").is_file():
        raise CheckpointError(f"{path} has no config.json")
    cfg = json.loads((path / "config.json").read_text())
    if cfg.get("using_state") or cfg.get("external_vision_encoder", "None") not in ("None", None):
        raise CheckpointError(f"{path}: using_state / external_vision_encoder DexVLA variants are not supported")
    head_config = cfg.get("policy_head_config") or {}
    train_timesteps = _train_timesteps(head_config, path / "config.json")  # before reading the tensors
    vlm = Qwen2VLConfig.from_hf(cfg)
    state = load_state_dict(str(path))
    using_film = bool(cfg.get("using_film", True))
    vlm_params = qwen2_vl_params_from_torch(state, vlm, ignore_prefixes=DEXVLA_EXTRA_PREFIXES)
    fusion_params = fusion_params_from_torch(state, vlm.text_config.hidden_size, using_film=using_film)
    # The head count is not visible in the tensors; DexVLA's config.json records it.
    num_heads = num_heads or head_config.get("num_heads")
    expert = scaledp_config_from_torch(state, prefix=_POLICY_PREFIX, num_heads=num_heads,
                                       inject_blocks=tuple(inject_blocks), point_dim=point_dim,
                                       num_train_timesteps=train_timesteps)
    expert_params = scaledp_params_from_torch(state, expert, prefix=_POLICY_PREFIX, injector_seed=injector_seed)
    options = dict(using_film=using_film, llm_loss_weight=float(cfg.get("llm_loss_weight", 1.0)),
                   eos_token_id=_token_id(cfg, "eos_token_id", QWEN2_VL_EOS_TOKEN_ID),
                   pad_token_id=_token_id(cfg, "pad_token_id", QWEN2_VL_PAD_TOKEN_ID))
    config = build_pointvla_config(vlm, expert, options, where=str(path / "config.json"))
    return PointVLA(config), {"vlm": vlm_params, "fusion": fusion_params, "expert": expert_params}
