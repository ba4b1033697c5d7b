"""LoRA (Hu et al., 2021) on chosen projections of the Qwen2 LM: y = x W + b + (alpha / rank) · (x A) B.

    lora = LoRAConfig(rank=16, alpha=16.0, targets=("q_proj", "v_proj"))
    dense = lora_dense(lora, "q_proj", features, use_bias=True, dtype=jnp.bfloat16)   # a LoRADense or nn.Dense
    merged = merge_lora(vlm_params, lora)         # kernel + scale · A B, adapters removed (float32 arithmetic)
    params = reconcile_lora(vlm_params, lora, rng)  # adds fresh adapters to a tree without them, or merges them

A targeted projection keeps the `kernel` and `bias` of `nn.Dense` at the same path and adds `lora_a`
(in, rank) and `lora_b` (rank, out). `lora_b` starts at zero, so the adapted model computes exactly
what the base model does until a step has trained it. `lora_a` starts as PEFT's (kaiming-uniform,
bound 1 / sqrt(in)). Freezing is the project's: a freeze section with `*lora_*` among its trainable
globs trains the adapters alone (configs/pointvla.py:lora).
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

# The projections of a Qwen2 decoder layer (transformers' names); LoRA may target any of them.
LM_PROJECTIONS = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")
LORA_A, LORA_B = "lora_a", "lora_b"
# PEFT's `kaiming_uniform_(a=sqrt(5))` on an (out, in) weight: uniform(-1/sqrt(in), 1/sqrt(in)).
lora_a_init = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")


@dataclasses.dataclass(frozen=True)
class LoRAConfig:
    """rank 0: no adapters (the base model). `targets` are projection names of `LM_PROJECTIONS`."""

    rank: int = 0
    alpha: float = 16.0
    targets: tuple[str, ...] = LM_PROJECTIONS

    def __post_init__(self):
        object.__setattr__(self, "targets", tuple(self.targets))
        if isinstance(self.rank, bool) or not isinstance(self.rank, int) or self.rank < 0:
            raise ValueError(f"lora_rank must be an integer >= 0 (0: no LoRA), got {self.rank!r}")
        if not self.alpha > 0:
            raise ValueError(f"lora_alpha must be > 0, got {self.alpha!r}")
        unknown = sorted(set(self.targets) - set(LM_PROJECTIONS))
        if unknown:
            raise ValueError(f"lora_targets {unknown} are no LM projections; known: {LM_PROJECTIONS}")
        if self.rank and not self.targets:
            raise ValueError("lora_targets is empty while lora_rank > 0: name the projections to adapt")

    @property
    def scale(self) -> float:
        return self.alpha / self.rank if self.rank else 0.0

    def adapts(self, name: str) -> bool:
        return bool(self.rank) and name in self.targets


class LoRADense(nn.Dense):
    """`nn.Dense` (same `kernel` / `bias`, same arithmetic) plus the low-rank update (alpha / rank) · (x A) B."""

    rank: int = 1
    scale: float = 1.0

    @nn.compact
    def __call__(self, inputs: Float[Array, "... I"]) -> Float[Array, "... O"]:
        base = super().__call__(inputs)
        a = self.param(LORA_A, lora_a_init, (jnp.shape(inputs)[-1], self.rank), self.param_dtype)
        b = self.param(LORA_B, nn.initializers.zeros_init(), (self.rank, self.features), self.param_dtype)
        dtype = self.dtype or base.dtype
        low_rank = (inputs.astype(dtype) @ a.astype(dtype)) @ b.astype(dtype)
        return base + (self.scale * low_rank).astype(base.dtype)


def lora_dense(lora: LoRAConfig | None, name: str, features: int, *, use_bias: bool, dtype) -> nn.Module:
    """The projection `name`: a LoRADense when `lora` adapts it, else the plain nn.Dense."""
    if lora is not None and lora.adapts(name):
        return LoRADense(features, use_bias=use_bias, dtype=dtype, rank=lora.rank, scale=lora.scale, name=name)
    return nn.Dense(features, use_bias=use_bias, dtype=dtype, name=name)


def _is_adapted(node) -> bool:
    return isinstance(node, dict) and LORA_A in node and LORA_B in node and "kernel" in node


def has_lora(params) -> bool:
    """Whether any module of the tree carries adapters."""
    if _is_adapted(params):
        return True
    return isinstance(params, dict) and any(has_lora(child) for child in params.values())


def merge_lora(params, lora: LoRAConfig):
    """The tree with every adapted kernel replaced by kernel + scale · A B and the adapters removed: the base
    model's structure, computing what the adapted one did. Merged kernels are float32 (a bfloat16 frozen
    kernel plus a float32 update would lose the update's low bits if rounded back)."""
    if _is_adapted(params):
        delta = jnp.asarray(params[LORA_A], jnp.float32) @ jnp.asarray(params[LORA_B], jnp.float32)
        merged = jnp.asarray(params["kernel"], jnp.float32) + lora.scale * delta
        return {k: merged if k == "kernel" else v for k, v in params.items() if k not in (LORA_A, LORA_B)}
    if isinstance(params, dict):
        return {k: merge_lora(v, lora) for k, v in params.items()}
    return params


def drop_lora(tree):
    """The tree without its `lora_a` / `lora_b` entries (e.g. a label tree beside `merge_lora`'s params)."""
    if isinstance(tree, dict):
        return {k: drop_lora(v) for k, v in tree.items() if k not in (LORA_A, LORA_B)}
    return tree


def add_lora(params, lora: LoRAConfig, rng: jax.Array, *, name: str = ""):
    """The tree with fresh adapters (A kaiming-uniform from `rng`, B zero, float32) on every targeted projection
    that has none; projections are recognised by their module name (`q_proj`, ...) and a `kernel` leaf."""
    if isinstance(params, dict) and "kernel" in params and lora.adapts(name) and LORA_A not in params:
        fan_in, features = np.shape(params["kernel"])
        key = jax.random.fold_in(rng, LM_PROJECTIONS.index(name))
        return {**params, LORA_A: lora_a_init(key, (fan_in, lora.rank), jnp.float32),
                LORA_B: jnp.zeros((lora.rank, features), jnp.float32)}
    if isinstance(params, dict):
        return {k: add_lora(v, lora, jax.random.fold_in(rng, i), name=k) for i, (k, v) in enumerate(params.items())}
    return params


def reconcile_lora(params, lora: LoRAConfig, rng: jax.Array, *, merge_scale: LoRAConfig | None = None):
    """Params that fit a model of `lora`: fresh adapters added where `lora` wants them (a base checkpoint), or
    the adapters of a checkpoint trained with `merge_scale` merged in where `lora` has none (rank 0)."""
    if has_lora(params) and not lora.rank:
        if merge_scale is None:
            raise ValueError("the checkpoint carries LoRA adapters but their scale (lora_alpha / lora_rank) is unknown")
        return merge_lora(params, merge_scale)
    return add_lora(params, lora, rng) if lora.rank else params
