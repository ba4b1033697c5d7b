"""Optimizer and freezing: AdamW with DexVLA's defaults, frozen subtrees chosen by glob patterns.

Freezing is expressed twice, as PointVLA needs both: `optax.multi_transform`
maps frozen leaves to `set_to_zero` (so the optimizer keeps no moments for
them and never moves them), and `stop_gradient_frozen` wraps them in
`jax.lax.stop_gradient` inside the loss (so no gradient is computed for them).

Freezing also decides storage: `cast_frozen` keeps the frozen leaves in `frozen_param_dtype` (bfloat16 at
paper size: half the bytes, and the bf16 compute rounds them so anyway) while the trainable ones stay
float32 master weights with float32 moments.

Parameter paths are the '/'-joined keys of the param tree, e.g.
`blocks_3/attn/qkv/kernel`; patterns are `fnmatch` globs over them (`*`
crosses '/').
"""

from __future__ import annotations

import fnmatch
import logging
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

TRAINABLE, FROZEN = "trainable", "frozen"

# PointVLA: the vanilla expert is frozen except its final layer (it adapts to the
# embodiment); the injector (point encoder included) is trained.
POINTVLA_FROZEN = ("*",)
POINTVLA_TRAINABLE = ("injector/*", "final_layer/*")
# `config.freeze` may name one of these (or give a section of frozen / trainable globs).
FREEZE_PRESETS = ("pointvla", "none")
LR_DECAYS = ("cosine", "linear", "constant")
# What frozen leaves may be stored in (`cast_frozen`); trainable leaves are always float32.
FROZEN_PARAM_DTYPES = ("float32", "bfloat16")


def param_paths(params) -> dict:
    """A tree like `params` whose leaves are their '/'-joined paths."""
    return jax.tree_util.tree_map_with_path(
        lambda path, _: "/".join(str(getattr(k, "key", getattr(k, "name", k))) for k in path), params)


def freeze_labels(params, frozen: Sequence[str] = (), trainable: Sequence[str] = ()) -> dict:
    """A label tree ("trainable" / "frozen") for `optax.multi_transform`.

    A leaf is frozen if its path matches a `frozen` pattern and no `trainable`
    pattern (trainable wins). A pattern that matches no parameter is an error,
    since it is almost always a typo.
    """
    paths = jax.tree_util.tree_leaves(param_paths(params))
    for pattern in (*frozen, *trainable):
        if not any(fnmatch.fnmatchcase(path, pattern) for path in paths):
            raise ValueError(f"freeze pattern {pattern!r} matches no parameter (paths look like {paths[:3]})")

    def label(path: str) -> str:
        if any(fnmatch.fnmatchcase(path, p) for p in trainable):
            return TRAINABLE
        return FROZEN if any(fnmatch.fnmatchcase(path, p) for p in frozen) else TRAINABLE

    return jax.tree_util.tree_map(label, param_paths(params))


def pointvla_freeze_labels(params, expert_prefix: str = "") -> dict:
    """PointVLA's default: the expert under `expert_prefix` frozen except final_layer; the injector trained.

    Everything outside the expert (e.g. the VLM) stays trainable, as in the paper's real-robot runs.
    """
    prefix = f"{expert_prefix.rstrip('/')}/" if expert_prefix else ""
    return freeze_labels(params, frozen=[prefix + p for p in POINTVLA_FROZEN],
                         trainable=[prefix + p for p in POINTVLA_TRAINABLE if _matches_any(params, prefix + p)])


def _matches_any(params, pattern: str) -> bool:
    return any(fnmatch.fnmatchcase(p, pattern) for p in jax.tree_util.tree_leaves(param_paths(params)))


def stop_gradient_frozen(params, labels):
    """`params` with every frozen leaf behind `jax.lax.stop_gradient`; call it inside the loss."""
    return jax.tree_util.tree_map(lambda p, label: jax.lax.stop_gradient(p) if label == FROZEN else p,
                                  params, labels)


def cast_frozen(params, labels, dtype: str = "float32"):
    """`params` with every frozen floating-point leaf stored in `dtype` (FROZEN_PARAM_DTYPES); trainable leaves
    as they are. Works on arrays and on `jax.ShapeDtypeStruct`s (an abstract state) alike."""
    if dtype not in FROZEN_PARAM_DTYPES:
        raise ValueError(f"frozen_param_dtype={dtype!r}: expected one of {FROZEN_PARAM_DTYPES}")
    target = jnp.dtype(dtype)

    def cast(leaf, label):
        if label != FROZEN or not jnp.issubdtype(leaf.dtype, jnp.floating) or leaf.dtype == target:
            return leaf
        if isinstance(leaf, jax.ShapeDtypeStruct):
            return jax.ShapeDtypeStruct(leaf.shape, target, sharding=leaf.sharding)
        return leaf.astype(target)

    return jax.tree_util.tree_map(cast, params, labels)


def dtypes_by_part(params, labels=None) -> dict[str, dict[str, str]]:
    """{top-level part: {"trainable" | "frozen": dtype names, '+'-joined when mixed}}: what an export records."""
    labels = labels if labels is not None else jax.tree_util.tree_map(lambda _: TRAINABLE, params)
    found: dict[str, dict[str, set]] = {}
    for (path, leaf), label in zip(jax.tree_util.tree_leaves_with_path(params), jax.tree_util.tree_leaves(labels)):
        part = str(getattr(path[0], "key", path[0])) if path else ""
        found.setdefault(part, {}).setdefault(label, set()).add(jnp.dtype(leaf.dtype).name)
    return {part: {label: "+".join(sorted(names)) for label, names in sorted(roles.items())}
            for part, roles in sorted(found.items())}


def count_parameters(params, labels=None) -> dict[str, int]:
    """{"trainable": n, "frozen": m, "total": n + m}; all trainable when `labels` is None."""
    sizes = [int(np.size(leaf)) for leaf in jax.tree_util.tree_leaves(params)]
    if labels is None:
        flags = [False] * len(sizes)
    else:
        flags = [FROZEN == label for label in jax.tree_util.tree_leaves(labels)]
    frozen = sum(size for size, is_frozen in zip(sizes, flags) if is_frozen)
    return {TRAINABLE: sum(sizes) - frozen, FROZEN: frozen, "total": sum(sizes)}


def log_parameter_counts(params, labels, logger: logging.Logger | None = None) -> dict[str, int]:
    counts = count_parameters(params, labels)
    (logger or logging.getLogger(__name__)).info(
        "parameters: %s trainable, %s frozen, %s total", f"{counts[TRAINABLE]:,}", f"{counts[FROZEN]:,}",
        f"{counts['total']:,}")
    return counts


def learning_rate_schedule(base_lr: float, total_steps: int, warmup_steps: int = 0,
                           decay: str = "cosine") -> optax.Schedule:
    """Linear warm-up to `base_lr`, then "cosine" (to 0), "linear" (to 0) or "constant"."""
    if decay not in LR_DECAYS:
        raise ValueError(f"unknown learning-rate decay {decay!r}; expected one of {LR_DECAYS}")
    decay_steps = max(total_steps - warmup_steps, 1)
    after = {
        "cosine": optax.cosine_decay_schedule(base_lr, decay_steps),
        "linear": optax.linear_schedule(base_lr, 0.0, decay_steps),
        "constant": optax.constant_schedule(base_lr),
    }[decay]
    if not warmup_steps:
        return after
    return optax.join_schedules([optax.linear_schedule(0.0, base_lr, warmup_steps), after], [warmup_steps])


def kernel_mask(params):
    """True for Dense kernels: DexVLA decays Linear weights only (no biases, norms or embeddings)."""
    return jax.tree_util.tree_map(lambda path: path.rsplit("/", 1)[-1] == "kernel", param_paths(params))


def make_optimizer(labels, learning_rate: float | optax.Schedule = 1e-4, b1: float = 0.9, b2: float = 0.95,
                   weight_decay: float = 1e-3, clip_grad_norm: float | None = None) -> optax.GradientTransformation:
    """AdamW (DexVLA's defaults: betas 0.9/0.95, weight decay 1e-3 on kernels) on trainable leaves only.

    `labels` comes from `freeze_labels` / `pointvla_freeze_labels`; frozen leaves get
    `set_to_zero`, so the optimizer state holds moments only for trainable ones.
    """
    adamw = optax.adamw(learning_rate, b1=b1, b2=b2, weight_decay=weight_decay, mask=kernel_mask)
    if clip_grad_norm:
        adamw = optax.chain(optax.clip_by_global_norm(clip_grad_norm), adamw)
    return optax.multi_transform({TRAINABLE: adamw, FROZEN: optax.set_to_zero()}, labels)
