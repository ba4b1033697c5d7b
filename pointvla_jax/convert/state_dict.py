"""PyTorch state dicts → Flax param trees whose module names mirror the torch ones.

A Flax path maps to a torch key by joining with "." and turning a trailing
`_<i>` (Flax's list naming, `layers_3`) into `.<i>`; leaves map as
`kernel` → `weight` transposed (a conv weight is flattened first: a Conv3d with
stride = kernel is a Dense over the flat patch), `scale`/`embedding` → `weight`,
`bias` → `bias`. Every mismatch is collected and reported in one error; a NaN or inf
weight is refused by name.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
from flax import traverse_util

from pointvla_jax.convert.torch_io import CheckpointError, check_finite, to_numpy

_LEAF_NAMES = {"kernel": "weight", "scale": "weight", "embedding": "weight", "bias": "bias"}


def torch_key(path: tuple[str, ...]) -> str:
    *modules, leaf = path
    if leaf not in _LEAF_NAMES:
        raise KeyError(f"no torch name for Flax leaf {'/'.join(path)}")
    return ".".join([re.sub(r"_(\d+)$", r".\1", m) for m in modules] + [_LEAF_NAMES[leaf]])


def _convert(leaf: str, value: np.ndarray) -> np.ndarray:
    if leaf == "kernel":
        return value.reshape(value.shape[0], -1).T
    return value


def params_from_state_dict(
    state_dict: Mapping[str, Any], shapes: Mapping[str, Any], *, prefix: str = "", what: str = "checkpoint",
    ignore_prefixes: Iterable[str] = (), optional: Iterable[str] = (), dtype: Any = None,
) -> tuple[dict, set[str]]:
    """Fill the param tree described by `shapes` (nested dict of arrays / ShapeDtypeStructs).

    Keys are looked up as `prefix + torch_key(path)`. Returns the params and the
    keys of `state_dict` under `prefix` that were used. Keys under `prefix` that
    are neither used, nor in `optional`, nor start with one of `ignore_prefixes`
    are reported as unexpected; missing and mis-shaped keys are reported too.
    """
    flat = traverse_util.flatten_dict(shapes)
    out, used, missing, misshaped = {}, set(), [], []
    for path, spec in flat.items():
        key = prefix + torch_key(path)
        if key not in state_dict:
            missing.append(f"{key} {tuple(spec.shape)}")
            continue
        used.add(key)
        value = _convert(path[-1], to_numpy(state_dict[key]))
        if value.shape != tuple(spec.shape):
            misshaped.append(f"{key}: got {tuple(to_numpy(state_dict[key]).shape)}, "
                             f"expected {tuple(spec.shape)} (as Flax {'/'.join(path)})")
            continue
        out[path] = value.astype(dtype) if dtype is not None else value
    ignore = tuple(ignore_prefixes)
    optional = set(optional)
    unexpected = sorted(k for k in state_dict if k.startswith(prefix) and k not in used
                        and k not in optional and not (ignore and k.startswith(ignore)))
    problems = ([f"missing: {m}" for m in missing] + [f"mis-shaped: {m}" for m in misshaped]
                + [f"unexpected: {u}" for u in unexpected])
    if problems:
        raise CheckpointError(f"{what}: {len(problems)} key problem(s):\n  " + "\n  ".join(problems))
    check_finite({key: state_dict[key] for key in sorted(used)}, what)
    return traverse_util.unflatten_dict(out), used
