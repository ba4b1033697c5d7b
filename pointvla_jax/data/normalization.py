"""State/action normalisation: statistics computed once per dataset, kept as JSON.

The statistics file (`dataset_statistics.json`, written beside the checkpoints
in the training workdir and read back at evaluation) is

  {"normalization": {"state": METHOD, "action": METHOD},   (one METHOD string: both)
   "datasets": {NAME: {"path": ..., "num_episodes": E, "num_steps": T,
                       "state":  {"mean": [S], "std": [S], "min": [S], "max": [S]},
                       "action": {"mean": [A], "std": [A], "min": [A], "max": [A]}}}}

with METHOD "mean_std" (zero mean, unit std) or "min_max" (to [-1, 1]). As in
DexVLA, the state is normalised by mean/std and actions to [-1, 1]: the DDIM
sampler clips its x0 estimate to [-1, 1] (clip_sample), so mean/std actions
would lose everything beyond one standard deviation (`ACTION_NORMALIZATIONS`).

`normalize` / `unnormalize` use only arithmetic operators, so the same code
runs on numpy arrays (evaluation) and tf tensors (the tf.data pipeline).
"""

from __future__ import annotations

import json
import os
import tempfile

import numpy as np

NORMALIZATIONS = ("mean_std", "min_max")
ACTION_NORMALIZATIONS = ("min_max",)  # what the clipping sampler can reproduce
QUANTITIES = ("state", "action")
STATISTICS_FILE = "dataset_statistics.json"
# A dimension that never moves (a locked joint) would otherwise divide by ~0;
# ACT clips the std the same way.
MIN_SCALE = 1e-2


def summarize(values: np.ndarray) -> dict:
    """mean/std/min/max over the rows of a (num_steps, D) array, as float32 arrays (D,)."""
    values = np.asarray(values, dtype=np.float64)
    return {
        "mean": values.mean(axis=0).astype(np.float32),
        "std": values.std(axis=0).astype(np.float32),
        "min": values.min(axis=0).astype(np.float32),
        "max": values.max(axis=0).astype(np.float32),
    }


def compute_statistics(builder, path: str = "", state_key: str = "state", action_key: str = "action") -> dict:
    """Statistics of state and action over every step of every episode of a dataset.

    Args:
      builder: a `tfds` builder (`tfds.builder_from_directory`).
      path: recorded in the statistics, for the reader's benefit.
      state_key, action_key: the observation / step keys to read (a key-mapped dataset's, `key_map.py`).
    Returns:
      {"path", "num_episodes", "num_steps", "state": {...}, "action": {...}} with
      float32 arrays of shape (state_dim,) and (action_dim,).
    """
    import tensorflow_datasets as tfds

    episodes = builder.as_dataset(split="train", decoders={"steps": tfds.decode.SkipDecoding()})
    episodes = episodes.map(
        lambda episode: (episode["steps"]["observation"][state_key], episode["steps"][action_key])
    )
    states, actions = [], []
    for state, action in episodes.as_numpy_iterator():
        states.append(state)
        actions.append(action)
    if not states:
        raise ValueError(f"dataset {builder.info.name} at {path}: no episodes to compute statistics from")
    return {
        "path": path,
        "num_episodes": len(states),
        "num_steps": int(sum(len(s) for s in states)),
        "state": summarize(np.concatenate(states)),
        "action": summarize(np.concatenate(actions)),
    }


def normalize(x, stats: dict, method: str):
    """Maps raw values to the network's range.

    Args:
      x: (..., D) numpy array or tf tensor.
      stats: {"mean", "std", "min", "max"}: (D,) float32.
      method: "mean_std" (zero mean, unit std) or "min_max" (to [-1, 1]).
    Returns:
      (..., D), same type as x.
    """
    offset, scale = _offset_scale(stats, method)
    return (x - offset) / scale


def unnormalize(x, stats: dict, method: str):
    """The inverse of `normalize`: (..., D) network values back to raw ones."""
    offset, scale = _offset_scale(stats, method)
    return x * scale + offset


def _offset_scale(stats: dict, method: str):
    if method == "mean_std":
        return stats["mean"], np.maximum(stats["std"], MIN_SCALE).astype(np.float32)
    if method == "min_max":
        half_range = np.maximum((stats["max"] - stats["min"]) / 2, MIN_SCALE / 2).astype(np.float32)
        return ((stats["max"] + stats["min"]) / 2).astype(np.float32), half_range
    raise ValueError(f"normalization: expected one of {NORMALIZATIONS}, got {method!r}")


def normalization_methods(normalization) -> dict[str, str]:
    """{"state": method, "action": method} of a statistics file's or a config's `normalization`.

    Accepts the mapping (a dict or ConfigDict with exactly the keys state and action) or one
    method string for both (statistics files written before the split); raises ValueError
    naming a missing or unknown key or method.
    """
    if isinstance(normalization, str):
        methods = {quantity: normalization for quantity in QUANTITIES}
    else:
        methods = dict(normalization)
        if set(methods) != set(QUANTITIES):
            raise ValueError(f"normalization: expected the keys {list(QUANTITIES)}, got {sorted(methods)}")
    for quantity, method in methods.items():
        if method not in NORMALIZATIONS:
            raise ValueError(f"normalization.{quantity}: expected one of {NORMALIZATIONS}, got {method!r}")
    return methods


def save_statistics(statistics: dict, path: str) -> None:
    """Writes statistics ({"normalization", "datasets"}) as JSON; `path` may be a folder."""
    if os.path.isdir(path):
        path = os.path.join(path, STATISTICS_FILE)

    def plain(value):
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        if isinstance(value, np.ndarray):
            return value.tolist()
        return value

    # Every host computes the same statistics and may write them: a private
    # temporary file and an atomic rename keep readers from seeing half a file.
    handle, temporary = tempfile.mkstemp(prefix=".statistics-", dir=os.path.dirname(os.path.abspath(path)))
    with os.fdopen(handle, "w") as f:
        json.dump(plain(statistics), f, indent=1)
    os.replace(temporary, path)


def load_statistics(path: str) -> dict:
    """Reads statistics written by `save_statistics`; vectors come back as float32 arrays."""
    if os.path.isdir(path):
        path = os.path.join(path, STATISTICS_FILE)
    with open(path) as f:
        statistics = json.load(f)
    if "datasets" not in statistics or "normalization" not in statistics:
        raise ValueError(f"{path}: not a statistics file (needs 'normalization' and 'datasets')")
    for entry in statistics["datasets"].values():
        for key in ("state", "action"):
            entry[key] = {k: np.asarray(v, dtype=np.float32) for k, v in entry[key].items()}
    return statistics
