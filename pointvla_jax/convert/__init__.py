"""PyTorch / safetensors checkpoints (DexVLA, Hugging Face layouts) → Flax parameter trees."""

from pointvla_jax.convert.qwen2_vl import load_qwen2_vl
from pointvla_jax.convert.scaledp import scaledp_config_from_torch, scaledp_params_from_torch, scaledp_params_to_torch
from pointvla_jax.convert.torch_io import CheckpointError, load_state_dict
from pointvla_jax.policy.checkpoint import load_params, save_params  # the format the converters write

__all__ = [
    "CheckpointError", "load_params", "load_qwen2_vl", "load_state_dict", "save_params", "scaledp_config_from_torch",
    "scaledp_params_from_torch", "scaledp_params_to_torch",
]
