"""Inference-ready exports: params only (frozen parts included, no optimizer), optionally bfloat16.

An export directory holds what `eval.py` and deployment need and nothing else:
  params/ + config.json          `convert.dexvla.save_pointvla` layout (loads with `load_pointvla`)
  dataset_statistics.json        normalisation of state and actions
  processor/                     tokenizer, chat template and image-processor config

An existing export is replaced whole: the new one is written to a staging
folder beside it and swapped in by renames (`pointvla_jax.staging`), so the final
path never holds a half-written export (a run killed mid-export leaves the old one).
"""

from __future__ import annotations

import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np

from pointvla_jax.convert.dexvla import load_pointvla, save_pointvla
from pointvla_jax.data.normalization import load_statistics, save_statistics
from pointvla_jax.staging import make_staging_dir, replace_directory

STATISTICS_FILE = "dataset_statistics.json"
PROCESSOR_DIR = "processor"


def export_policy(directory: str, policy, params, statistics: dict, processor_dir: str, dtype: str = "float32",
                  **metadata) -> str:
    """Writes an export of `params` (cast to `dtype`: "float32" or "bfloat16"); returns the directory."""
    if dtype not in ("float32", "bfloat16"):
        raise ValueError(f"export dtype must be 'float32' or 'bfloat16', got {dtype!r}")
    cast = jax.tree_util.tree_map(lambda x: np.asarray(jnp.asarray(x, dtype)), jax.device_get(params))

    def write(staging: str) -> None:
        save_pointvla(staging, policy, cast, export_dtype=dtype, **metadata)
        save_statistics(statistics, os.path.join(staging, STATISTICS_FILE))
        shutil.copytree(processor_dir, os.path.join(staging, PROCESSOR_DIR))

    return write_replacing(directory, write)


def write_replacing(directory: str, write) -> str:
    """Calls `write(path)` on a fresh path beside `directory`, then swaps the result in; returns `directory`.

    The staging folder (`pointvla_jax.staging`) is removed whatever happens; ones left
    by killed writers are removed by the next export.
    """
    directory = os.path.abspath(directory.rstrip("/"))
    parent, name = os.path.split(directory)
    staging = make_staging_dir(parent, name, "export")
    try:
        staged = os.path.join(staging, name)
        write(staged)
        replace_directory(staged, directory)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return directory


def load_exported_policy(directory: str):
    """(policy, float32 params, statistics, processor directory) of an export."""
    policy, params = load_pointvla(directory)
    params = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32), params)
    statistics = load_statistics(os.path.join(directory, STATISTICS_FILE))
    return policy, params, statistics, os.path.join(directory, PROCESSOR_DIR)
