"""Converted parameter trees on disk: an orbax checkpoint plus a JSON description of the model.

Layout of a converted checkpoint directory:
  params/       orbax StandardCheckpointer tree of float32 numpy arrays
  config.json   {"scaledp": {...ScaleDPConfig fields...}, "source": ..., ...}
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil

import orbax.checkpoint as ocp

from pointvla_jax.convert.torch_io import CheckpointError
from pointvla_jax.models.scaledp import ScaleDPConfig
from pointvla_jax.staging import make_staging_dir, replace_directory


def is_converted_checkpoint(directory: str) -> bool:
    """Whether `directory` looks like a `save_params` output (config.json and params/)."""
    return os.path.isfile(os.path.join(directory, "config.json")) and os.path.isdir(os.path.join(directory, "params"))


def check_output_dir(directory: str, overwrite: bool) -> str:
    """The absolute destination, or CheckpointError when `save_params` would refuse it (call it before slow work)."""
    directory = os.path.abspath(directory)
    if os.path.exists(directory):
        if not overwrite:
            raise CheckpointError(f"--out {directory} exists; pass --overwrite to replace it (the new checkpoint "
                                  "is written beside it and swapped in only when complete)")
        if not is_converted_checkpoint(directory) and (not os.path.isdir(directory) or os.listdir(directory)):
            raise CheckpointError(f"--out {directory} exists and is not a converted checkpoint (no config.json "
                                  "and params/): refusing to replace it; choose another --out")
    return directory


def save_params(directory: str, params, scaledp_config: ScaleDPConfig, overwrite: bool = False, **metadata) -> str:
    """Writes `params` and the config to `directory`, all or nothing.

    Everything is written to a staging folder beside `directory` and moved into place when
    complete (`pointvla_jax.staging`), so a killed conversion leaves no half checkpoint and an
    existing one stays whole until the new one replaces it.

    Args:
      directory: the destination (created).
      params: the param tree (numpy or jax arrays).
      scaledp_config: stored in config.json.
      overwrite: replace an existing converted checkpoint; without it an existing `directory`
        is an error. A directory that is not a converted checkpoint (nor empty) is never replaced.
      metadata: more config.json entries.
    Raises:
      CheckpointError: `directory` exists (without overwrite), or is something else.
    """
    directory = check_output_dir(directory, overwrite)
    parent, name = os.path.split(directory)
    staging = make_staging_dir(parent, name, "convert")
    try:
        checkpointer = ocp.StandardCheckpointer()
        checkpointer.save(os.path.join(staging, "params"), params)
        checkpointer.wait_until_finished()
        description = {"scaledp": dataclasses.asdict(scaledp_config), **metadata}
        with open(os.path.join(staging, "config.json"), "w") as handle:
            json.dump(description, handle, indent=2, default=list)
        replace_directory(staging, directory)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return directory


def load_params(directory: str) -> tuple[dict, ScaleDPConfig, dict]:
    """(params as numpy arrays, ScaleDPConfig, the whole config.json) of a directory from `save_params`."""
    directory = os.path.abspath(directory)
    config_path = os.path.join(directory, "config.json")
    if not os.path.isfile(config_path):
        hint = ""
        if os.path.isdir(os.path.join(directory, "export")):
            hint = f"; it looks like a training workdir: its export is {os.path.join(directory, 'export')}"
        raise FileNotFoundError(f"{directory} is not a converted checkpoint: no config.json{hint}")
    with open(config_path) as handle:
        description = json.load(handle)
    if "scaledp" not in description or not os.path.isdir(os.path.join(directory, "params")):
        raise CheckpointError(
            f"{directory} is not a converted checkpoint (its config.json has no 'scaledp' entry or there is no "
            "params/): a DexVLA or Hugging Face checkpoint must be converted first with "
            "python -m pointvla_jax.convert dexvla --checkpoint DIR --out OUT")
    fields = description["scaledp"]
    for name in ("inject_blocks", "skip_blocks"):
        fields[name] = tuple(fields.get(name, ()))
    config = ScaleDPConfig(**fields)
    params = ocp.StandardCheckpointer().restore(os.path.join(directory, "params"))
    return params, config, description
