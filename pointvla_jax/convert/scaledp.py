"""DexVLA `policy_head.*` (PyTorch ScaleDP) → Flax parameters of `pointvla_jax.models.scaledp.ScaleDP`.

PyTorch `Linear.weight` is (out, in); Flax `Dense.kernel` is its transpose.
Every tensor of the checkpoint under the prefix must map to a parameter and
every parameter of the vanilla expert must be present, with the right shape;
otherwise one `CheckpointError` lists all the missing, unexpected and
mis-shaped names. The injector is not part of a DexVLA checkpoint: when the
config injects points, it is initialised fresh (zero adapter outputs, so the
converted PointVLA expert still computes exactly what the DexVLA expert did).
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Mapping

import jax
import numpy as np

from pointvla_jax.convert.torch_io import CheckpointError, as_numpy_state_dict, check_finite
from pointvla_jax.models.parameters import reconcile_injector
from pointvla_jax.models.scaledp import SCALEDP_SIZES, ScaleDPConfig, init_scaledp

# torch module path (without .weight/.bias) → Flax module path, for the parts outside the blocks.
_FIXED_MODULES = {
    "combine.0": ("combine", "fc_0"),
    "combine.2": ("combine", "fc_1"),
    "combine.4": ("combine", "fc_2"),
    "x_embedder": ("x_embedder",),
    "t_embedder.mlp.0": ("t_embedder", "fc_0"),
    "t_embedder.mlp.2": ("t_embedder", "fc_1"),
    "cond_obs_emb": ("cond_obs_emb",),
    "final_layer.linear": ("final_layer", "linear"),
    "final_layer.adaLN_modulation.1": ("final_layer", "adaLN_modulation"),
}
_BLOCK_MODULES = {
    "attn.qkv": ("attn", "qkv"),
    "attn.proj": ("attn", "proj"),
    "mlp.fc1": ("mlp", "fc1"),
    "mlp.fc2": ("mlp", "fc2"),
    "adaLN_modulation.1": ("adaLN_modulation",),
}
_BLOCK_KEY = re.compile(r"blocks\.(\d+)\.(.+)\.(weight|bias)$")


def _flax_path(name: str) -> tuple[tuple[str, ...], bool] | None:
    """(Flax path, is a Linear weight needing a transpose) of a torch name without prefix, or None."""
    if name == "pos_embed":
        return ("pos_embed",), False
    match = _BLOCK_KEY.match(name)
    if match:
        index, module, leaf = match.groups()
        if module in _BLOCK_MODULES:
            return (f"blocks_{int(index)}", *_BLOCK_MODULES[module], "kernel" if leaf == "weight" else "bias"), \
                leaf == "weight"
        return None
    module, _, leaf = name.rpartition(".")
    if module in _FIXED_MODULES and leaf in ("weight", "bias"):
        return (*_FIXED_MODULES[module], "kernel" if leaf == "weight" else "bias"), leaf == "weight"
    return None


def _strip_prefix(state_dict: Mapping[str, np.ndarray], prefix: str) -> dict[str, np.ndarray]:
    return {name[len(prefix):]: value for name, value in state_dict.items() if name.startswith(prefix)}


def scaledp_config_from_torch(state_dict: Mapping, prefix: str = "policy_head.", num_heads: int | None = None,
                              **overrides) -> ScaleDPConfig:
    """The ScaleDPConfig a DexVLA policy head's tensors imply.

    The head count is not visible in the tensors: it defaults to that of the
    named size with the same depth and width (ScaleDP_H, ScaleDP_L), else must be given.
    """
    tensors = _strip_prefix(state_dict, prefix)
    needed = ["x_embedder.weight", "pos_embed", "cond_obs_emb.weight", "combine.0.weight", "t_embedder.mlp.0.weight",
              "blocks.0.mlp.fc1.weight"]
    absent = [prefix + name for name in needed if name not in tensors]
    if absent:
        raise CheckpointError(f"cannot infer the ScaleDP config: missing {absent}")
    shape = lambda name: tuple(np.shape(tensors[name]))
    width, action_dim = shape("x_embedder.weight")
    cond_dim = shape("cond_obs_emb.weight")[1]
    depth = 1 + max(int(m.group(1)) for m in map(_BLOCK_KEY.match, tensors) if m)
    if num_heads is None:
        named = [size for size in SCALEDP_SIZES.values() if (size["depth"], size["width"]) == (depth, width)]
        if not named:
            raise CheckpointError(f"a ScaleDP of depth {depth} and width {width} is no named size: pass num_heads")
        num_heads = named[0]["num_heads"]
    detected = dict(
        depth=depth, width=width, num_heads=num_heads, action_dim=action_dim,
        state_dim=shape("combine.0.weight")[1] - cond_dim, cond_dim=cond_dim, horizon=shape("pos_embed")[1],
        mlp_ratio=shape("blocks.0.mlp.fc1.weight")[0] / width, combine_hidden_dim=shape("combine.0.weight")[0],
        frequency_dim=shape("t_embedder.mlp.0.weight")[1], bf16_timestep_embedding=True)
    return ScaleDPConfig(**{**detected, **overrides})


_ARCHITECTURE_FIELDS = ("depth", "width", "action_dim", "state_dim", "cond_dim", "horizon", "mlp_ratio",
                        "combine_hidden_dim", "frequency_dim")


def scaledp_params_from_torch(state_dict: Mapping, cfg: ScaleDPConfig, prefix: str = "policy_head.",
                              injector_seed: int = 0) -> dict:
    """Flax params of `ScaleDP(cfg)` from a DexVLA state dict (name → torch.Tensor or np.ndarray).

    Tensors of any float dtype (bfloat16 included) become float32. With
    `cfg.inject_blocks`, the injector is initialised from `injector_seed`.
    Raises `CheckpointError` listing every missing, unexpected or mis-shaped
    tensor, and any size that disagrees with `cfg`.
    """
    tensors = _strip_prefix(as_numpy_state_dict(state_dict), prefix)
    if not tensors:
        raise CheckpointError(f"the state dict has no tensor under prefix {prefix!r} "
                              f"(first keys: {sorted(state_dict)[:5]})")
    try:
        detected = scaledp_config_from_torch(tensors, prefix="", num_heads=cfg.num_heads)
    except CheckpointError:
        detected = None  # too incomplete to read sizes from: the key check below lists what is missing
    if detected is not None:
        disagree = [f"{field}: checkpoint {getattr(detected, field)}, config {getattr(cfg, field)}"
                    for field in _ARCHITECTURE_FIELDS if getattr(detected, field) != getattr(cfg, field)]
        if disagree:
            raise CheckpointError("the checkpoint does not fit the ScaleDPConfig: " + "; ".join(disagree))

    vanilla = dataclasses.replace(cfg, inject_blocks=(), skip_blocks=())
    template = jax.eval_shape(lambda: init_scaledp(vanilla, jax.random.PRNGKey(0)))
    expected = {path: leaf.shape for path, leaf in _flatten(template).items()}

    params, unexpected, misshaped = {}, [], []
    for name, value in sorted(tensors.items()):
        mapped = _flax_path(name)
        if mapped is None or mapped[0] not in expected:
            unexpected.append(prefix + name)
            continue
        path, transpose = mapped
        array = np.asarray(value, dtype=np.float32)
        array = array.T if transpose else array
        if array.shape != expected[path]:
            want = expected[path][::-1] if transpose else expected[path]
            misshaped.append(f"{prefix}{name}: {tuple(np.shape(value))}, expected {tuple(want)}")
            continue
        params[path] = array
    missing = sorted(prefix + _torch_name(path) for path in expected if path not in params and
                     not any(m.startswith(prefix + _torch_name(path) + ":") for m in misshaped))
    problems = []
    if missing:
        problems.append(f"missing {len(missing)}: {missing}")
    if unexpected:
        problems.append(f"unexpected {len(unexpected)}: {unexpected}")
    if misshaped:
        problems.append(f"mis-shaped {len(misshaped)}: {misshaped}")
    if problems:
        raise CheckpointError("DexVLA ScaleDP checkpoint does not match the model; " + "; ".join(problems))
    check_finite({prefix + name: value for name, value in tensors.items()}, "DexVLA ScaleDP checkpoint")

    return reconcile_injector(cfg, _unflatten(params), injector_seed)


def _torch_name(path: tuple[str, ...]) -> str:
    """The DexVLA name of a Flax path (for error messages)."""
    leaf = {"kernel": "weight", "bias": "bias"}.get(path[-1], path[-1])
    if path[0].startswith("blocks_"):
        module = {v: k for k, v in _BLOCK_MODULES.items()}[path[1:-1]]
        return f"blocks.{path[0][len('blocks_'):]}.{module}.{leaf}"
    if path == ("pos_embed",):
        return "pos_embed"
    module = {v: k for k, v in _FIXED_MODULES.items()}[path[:-1]]
    return f"{module}.{leaf}"


def _flatten(tree, parent: tuple[str, ...] = ()) -> dict[tuple[str, ...], object]:
    flat = {}
    for key, value in tree.items():
        if isinstance(value, Mapping):
            flat.update(_flatten(value, (*parent, key)))
        else:
            flat[(*parent, key)] = value
    return flat


def _unflatten(flat: Mapping[tuple[str, ...], object]) -> dict:
    tree: dict = {}
    for path, value in flat.items():
        node = tree
        for key in path[:-1]:
            node = node.setdefault(key, {})
        node[path[-1]] = value
    return tree


def scaledp_params_to_torch(params: Mapping, prefix: str = "policy_head.") -> dict[str, np.ndarray]:
    """The inverse map for the vanilla expert (injector excluded): Flax params → DexVLA-named numpy arrays."""
    flat = _flatten({k: v for k, v in params.items() if k != "injector"})
    return {prefix + _torch_name(path): (np.asarray(v).T if path[-1] == "kernel" else np.asarray(v))
            for path, v in flat.items()}
