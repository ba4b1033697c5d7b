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
import shutil
from pathlib import Path

import orbax.checkpoint as ocp

from pointvla_jax.core.errors import (
    CheckpointError,
    DiskFullError,
    disk_full_cause,
    space_report,
    training_workdir_hint,
)
from pointvla_jax.core.run_lock import DirectoryLock
from pointvla_jax.core.staging import make_staging_dir, replace_directory
from pointvla_jax.models.config_builder import build_pointvla_config, scaledp_config_from_fields
from pointvla_jax.models.pointvla import PointVLA, PointVLAConfig
from pointvla_jax.models.scaledp import ScaleDPConfig

CONFIG_FILE = "config.json"
PARAMS_DIR = "params"


def is_converted_checkpoint(directory: str) -> bool:
    """Whether `directory` looks like a `save_params` output (config.json and params/)."""
    return os.path.isfile(os.path.join(directory, CONFIG_FILE)) and os.path.isdir(os.path.join(directory, PARAMS_DIR))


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
    complete (`pointvla_jax.core.staging`), so a killed conversion leaves no half checkpoint and an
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
      DirectoryBusyError: another process is writing `directory` now (`core.run_lock`).
      DiskFullError: the disk filled up (one line; an existing checkpoint at `directory` is unchanged).
    """
    with DirectoryLock.for_output(directory, "a checkpoint save"):  # one writer: a second one is refused at once
        directory = check_output_dir(directory, overwrite)
        parent, name = os.path.split(directory)
        staging = make_staging_dir(parent, name, "convert")
        drop_closed_event_loop_reports()  # before the save: a failing one reports the closed loop from then on
        try:
            checkpointer = ocp.StandardCheckpointer(multiprocessing_options=_this_process_only())
            checkpointer.save(os.path.join(staging, PARAMS_DIR), params)
            checkpointer.wait_until_finished()
            description = {"scaledp": dataclasses.asdict(scaledp_config), **metadata}
            with open(os.path.join(staging, CONFIG_FILE), "w") as handle:
                json.dump(description, handle, indent=2, default=list)
            replace_directory(staging, directory)
        except Exception as error:
            cause = disk_full_cause(error)
            if cause is None:
                raise
            import jax

            needed = sum(int(getattr(leaf, "nbytes", 0)) for leaf in jax.tree_util.tree_leaves(params))
            before = "the previous checkpoint there is unchanged" if os.path.isdir(directory) else "nothing was written"
            raise DiskFullError(f"no space left on device while writing {directory} ({space_report(parent, needed)}; "
                                f"{cause}); {before}: free space and run it again") from None
        finally:
            shutil.rmtree(staging, ignore_errors=True)
    return directory


def drop_closed_event_loop_reports() -> None:
    """When an orbax save fails (a full disk, reported in one line), TensorStore's callbacks for the writes still in
    flight find orbax's asyncio loop closed, and each prints a traceback through `sys.excepthook` (`RuntimeError:
    Event loop is closed`, up to hundreds of lines around the one that matters, some at exit). Called before a
    save, this drops those reports for the rest of the process; every other uncaught error is reported as
    before."""
    import sys

    previous = sys.excepthook
    if getattr(previous, "drops_closed_event_loop", False):
        return

    def hook(kind, value, traceback):
        if not (issubclass(kind, RuntimeError) and str(value) == "Event loop is closed"):
            previous(kind, value, traceback)

    hook.drops_closed_event_loop = True
    sys.excepthook = hook


def _this_process_only() -> ocp.options.MultiprocessingOptions:
    """Orbax options for a save that this process makes alone (of host arrays), even in a multi-process job:
    by default orbax makes every process meet at its barriers, and the others never join a policy's save."""
    import jax

    if jax.process_count() == 1:
        return ocp.options.MultiprocessingOptions()
    index = jax.process_index()
    return ocp.options.MultiprocessingOptions(primary_host=index, active_processes={index},
                                              barrier_sync_key_prefix=f"save_params_{index}")


def read_description(directory: str) -> dict:
    """The config.json of a checkpoint directory (checked to be one of this format)."""
    directory = os.path.abspath(directory)
    config_path = os.path.join(directory, CONFIG_FILE)
    if not os.path.isfile(config_path):
        raise FileNotFoundError(f"{directory} is not a converted checkpoint: no {CONFIG_FILE}"
                                f"{training_workdir_hint(directory)}")
    with open(config_path) as handle:
        description = json.load(handle)
    hint = training_workdir_hint(directory)
    if hint and "scaledp" not in description:  # a training workdir's config.json is the training config
        raise CheckpointError(f"{directory} is not a checkpoint{hint}")
    if "scaledp" not in description or not os.path.isdir(os.path.join(directory, PARAMS_DIR)):
        raise CheckpointError(
            f"{directory} is not a converted checkpoint (its {CONFIG_FILE} has no 'scaledp' entry or there is no "
            f"{PARAMS_DIR}/): a DexVLA or Hugging Face checkpoint must be converted first with "
            "python -m pointvla_jax.convert dexvla --checkpoint DIR --out OUT")
    return description


def load_params(directory: str) -> tuple[dict, ScaleDPConfig, dict]:
    """(params as numpy arrays, ScaleDPConfig, the whole config.json) of a directory from `save_params`."""
    description = read_description(directory)
    try:
        config = scaledp_config_from_fields(description["scaledp"], f"{_config_path(directory)} scaledp")
    except ValueError as error:
        raise CheckpointError(str(error)) from None
    return _restore_params(directory), config, description


def _restore_params(directory: str) -> dict:
    """The params of `directory`; a CheckpointError naming the directory when they cannot be read (a file under
    params/ deleted or truncated gives orbax's low-level text, e.g. "Truncated Zstd-compressed stream")."""
    path = os.path.join(os.path.abspath(directory), PARAMS_DIR)
    try:
        return ocp.StandardCheckpointer().restore(path)
    except (ValueError, OSError, RuntimeError, KeyError) as error:
        if disk_full_cause(error) is not None:
            raise
        lines = [line.strip() for line in str(error).splitlines() if line.strip()]
        detail = lines[0][:300] if lines else type(error).__name__
        raise CheckpointError(f"{path}: the params cannot be read ({type(error).__name__}: {detail}); a file under "
                              "it is missing or damaged: write the export (or conversion) again") from error


def describe_pointvla(config: PointVLAConfig) -> dict:
    """The config.json entries of a whole policy (`pointvla_config_from_description` reads them back)."""
    return dict(qwen2_vl=dataclasses.asdict(config.vlm),
                pointvla={f.name: getattr(config, f.name) for f in dataclasses.fields(config)
                          if f.name not in ("vlm", "expert")})


def pointvla_config_from_description(description: dict, directory: str = "") -> PointVLAConfig:
    if "qwen2_vl" not in description:
        raise CheckpointError(f"{directory} is a converted expert only, not a whole PointVLA policy")
    if "pointvla" not in description:
        raise CheckpointError(f"{_config_path(directory)} has a 'qwen2_vl' entry but no 'pointvla' one (the policy "
                              "options): it was not written by save_pointvla")
    try:
        return build_pointvla_config(description["qwen2_vl"], description["scaledp"], description["pointvla"],
                                     where=_config_path(directory))
    except ValueError as error:  # a description this version cannot read is a checkpoint error
        raise CheckpointError(str(error)) from None


def _config_path(directory: str) -> str:
    return os.path.join(os.path.abspath(directory), CONFIG_FILE) if directory else CONFIG_FILE


def save_pointvla(out: str | Path, model: PointVLA, params: dict, **metadata) -> str:
    """Writes a whole policy's params (as given: cast them first for another dtype) and its config."""
    return save_params(str(out), params, model.config.expert, **describe_pointvla(model.config), **metadata)


def load_pointvla(directory: str | Path) -> tuple[PointVLA, dict]:
    """The model and params of a directory written by `save_pointvla` (the `dexvla` CLI, an export)."""
    description = read_description(str(directory))
    config = pointvla_config_from_description(description, str(directory))
    return PointVLA(config), _restore_params(str(directory))
