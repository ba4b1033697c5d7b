"""Inference-ready exports: params only (frozen parts included, no optimizer), optionally bfloat16.

An export directory holds what `eval.py` and deployment need and nothing else:
  params/ + config.json          `convert.dexvla.save_pointvla` layout (loads with `load_pointvla`)
  dataset_statistics.json        normalisation of state and actions
  processor/                     tokenizer, chat template and image-processor config

An existing export is replaced whole: the new one is written to a staging
directory beside it and swapped in by renames, so the final path never holds a
half-written export (a run killed mid-export leaves the old one, or none).
"""

from __future__ import annotations

import glob
import logging
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np

from pointvla_jax.convert.dexvla import load_pointvla, save_pointvla
from pointvla_jax.data.normalization import load_statistics, save_statistics

logger = logging.getLogger(__name__)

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

    return replace_directory(directory, write)


def replace_directory(directory: str, write) -> str:
    """Calls `write(staging)` on a fresh sibling directory, then swaps it in for `directory`; returns `directory`.

    Leftovers of an earlier interrupted swap are resolved first: a staging
    directory is removed, and a set-aside old directory is put back when
    `directory` itself is missing.
    """
    directory = os.path.abspath(directory.rstrip("/"))
    parent, name = os.path.split(directory)
    os.makedirs(parent, exist_ok=True)
    for leftover in glob.glob(os.path.join(parent, f".{name}.staging-*")):
        shutil.rmtree(leftover)
    for leftover in glob.glob(os.path.join(parent, f".{name}.old-*")):
        if os.path.exists(directory):
            shutil.rmtree(leftover)
        else:
            os.rename(leftover, directory)
    staging = os.path.join(parent, f".{name}.staging-{os.getpid()}")
    try:
        write(staging)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    if os.path.exists(directory):
        old = os.path.join(parent, f".{name}.old-{os.getpid()}")
        os.rename(directory, old)
        os.rename(staging, directory)
        shutil.rmtree(old)
        logger.info("replaced the export in %s", directory)
    else:
        os.rename(staging, directory)
    return directory


def load_exported_policy(directory: str):
    """(policy, float32 params, statistics, processor directory) of an export."""
    policy, params = load_pointvla(directory)
    params = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32), params)
    statistics = load_statistics(os.path.join(directory, STATISTICS_FILE))
    return policy, params, statistics, os.path.join(directory, PROCESSOR_DIR)
