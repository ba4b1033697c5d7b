"""The project's checkpoint format: a parameter tree on disk plus a JSON description of the model.

    save_pointvla(directory, model, params, **metadata)   # a whole PointVLA (VLM + fusion + expert)
    model, params = load_pointvla(directory)
    save_params(directory, expert_params, scaledp_config, **metadata)   # a converted expert alone
    params, scaledp_config, description = load_params(directory)

Layout of such a directory:
  params/       orbax StandardCheckpointer tree of numpy arrays
  config.json   {"scaledp": {ScaleDPConfig fields}, "qwen2_vl": {...}, "pointvla": {PointVLAConfig options},
                 "source": ..., any metadata}  ("qwen2_vl"/"pointvla" only for a whole policy)

`convert` writes it, training starts from it (`init_checkpoint`) and exports it, and a policy
export (`pointvla_jax.policy.export`) is this plus what inference needs around the model.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import orbax.checkpoint as ocp

from pointvla_jax.models.pointvla import PointVLA, PointVLAConfig
from pointvla_jax.models.qwen2_vl_config import Qwen2VLConfig
from pointvla_jax.models.scaledp import ScaleDPConfig

CONFIG_FILE = "config.json"
PARAMS_DIR = "params"


class CheckpointFormatError(ValueError):
    """A directory that is not (or not the right kind of) checkpoint of this project."""


def save_params(directory: str, params, scaledp_config: ScaleDPConfig, **metadata) -> str:
    """Writes `params` and the config to `directory` (created; an existing params/ is an error)."""
    directory = os.path.abspath(directory)
    os.makedirs(directory, exist_ok=True)
    checkpointer = ocp.StandardCheckpointer()
    checkpointer.save(os.path.join(directory, PARAMS_DIR), params)
    checkpointer.wait_until_finished()
    description = {"scaledp": dataclasses.asdict(scaledp_config), **metadata}
    with open(os.path.join(directory, CONFIG_FILE), "w") as handle:
        json.dump(description, handle, indent=2, default=list)
    return directory


def read_description(directory: str) -> dict:
    """The config.json of a checkpoint directory."""
    config_path = os.path.join(os.path.abspath(directory), CONFIG_FILE)
    if not os.path.isfile(config_path):
        raise CheckpointFormatError(f"{directory} is not a converted checkpoint: no {CONFIG_FILE}")
    with open(config_path) as handle:
        return json.load(handle)


def _scaledp_config(fields: dict) -> ScaleDPConfig:
    fields = dict(fields)
    for name in ("inject_blocks", "skip_blocks"):
        fields[name] = tuple(fields.get(name, ()))
    return ScaleDPConfig(**fields)


def load_params(directory: str) -> tuple[dict, ScaleDPConfig, dict]:
    """(params as numpy arrays, ScaleDPConfig, the whole config.json) of a directory from `save_params`."""
    description = read_description(directory)
    config = _scaledp_config(description["scaledp"])
    params = ocp.StandardCheckpointer().restore(os.path.join(os.path.abspath(directory), PARAMS_DIR))
    return params, config, description


def describe_pointvla(config: PointVLAConfig) -> dict:
    """The config.json entries of a whole policy (`pointvla_config_from_description` reads them back)."""
    return dict(qwen2_vl=dataclasses.asdict(config.vlm),
                pointvla={f.name: getattr(config, f.name) for f in dataclasses.fields(config)
                          if f.name not in ("vlm", "expert")})


def pointvla_config_from_description(description: dict, directory: str = "") -> PointVLAConfig:
    if "qwen2_vl" not in description:
        raise CheckpointFormatError(f"{directory} is a converted expert only, not a whole PointVLA policy")
    return PointVLAConfig(vlm=Qwen2VLConfig.from_hf(description["qwen2_vl"]),
                          expert=_scaledp_config(description["scaledp"]), **description["pointvla"])


def save_pointvla(out: str | Path, model: PointVLA, params: dict, **metadata) -> str:
    """Writes a whole policy's params (as given: cast them first for another dtype) and its config."""
    return save_params(str(out), params, model.config.expert, **describe_pointvla(model.config), **metadata)


def load_pointvla(directory: str | Path) -> tuple[PointVLA, dict]:
    """The model and params of a directory written by `save_pointvla` (the `dexvla` CLI, an export)."""
    description = read_description(str(directory))
    config = pointvla_config_from_description(description, str(directory))
    params = ocp.StandardCheckpointer().restore(os.path.join(os.path.abspath(str(directory)), PARAMS_DIR))
    return PointVLA(config), params
