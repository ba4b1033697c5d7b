"""The config boundary of the CLIs: a whole config checked once before any work, the keys one quantity ties
together, and the options a config file takes after its colon.

  validate_config(config, "train")                  # train.py, before jax.distributed starts
  validate_config(config, "train", num_devices=8)   # a dry run, which knows its devices
  validate_config(config, "eval")                   # eval.py and the eval tools

Each section is checked by its owner (`training.config`, `models.config_section`,
`data.processor_config`, `data.pipeline`, `eval.config`); here the sections are assembled into the
reference config every key is checked against, and the checks that span two sections are made. Nothing
here reads a dataset, builds a model or touches a device; every error is a ValueError naming the key, the
bad value and how to fix it.

A config sets each quantity once; the keys that repeat it for another section are references
(ml_collections FieldReferences), so an override of the source (`--config.model.expert.horizon=8`)
changes both (`tie_config_keys`):

  data.chunk_size            = model.expert.horizon
  data.point_cloud.point_dim = model.expert.point_dim
  data.cameras               = processor.camera_sizes (its cameras, in order, are the batch's)
  data.batch_size, data.seed = batch_size, seed
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence

import ml_collections

from pointvla_jax.core.config_checks import check_config_keys
from pointvla_jax.data.pipeline import get_data_config, validate_data_config
from pointvla_jax.data.processor_config import get_processor_config, validate_processor_config
from pointvla_jax.eval.config import add_eval_keys, check_execution_horizon, check_prompts_fit, validate_eval_config
from pointvla_jax.models.config_section import DATACLASS_SECTIONS, get_model_config, validate_model_config
from pointvla_jax.training.config import check_device_split, get_training_config, validate_training_config

MODES = ("train", "eval")
# Sections whose keys are free names (datasets, cameras, freeze globs) or dataclass fields (the model sizes,
# which `validate_model_config` checks against the dataclasses themselves).
FREE_SECTIONS = ("datasets", "camera_sizes", "cameras", "freeze") + DATACLASS_SECTIONS


def reference_config() -> ml_collections.ConfigDict:
    """Every section with its defaults: the keys a training config (which also evaluates) may have."""
    config = get_training_config()
    config.model = get_model_config()
    config.processor = get_processor_config()
    config.data = get_data_config()
    return add_eval_keys(config)


def tie_config_keys(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """Makes the data section's repeated keys references to their sources (the table above)."""
    config.data.chunk_size = config.model.expert.get_ref("horizon")
    config.data.point_cloud.point_dim = config.model.expert.get_ref("point_dim")
    # The pipeline reads the cameras of a mapping as its keys, in order: a plain reference follows every
    # override of processor.camera_sizes.
    del config.data["cameras"]
    config.data.cameras = config.processor.get_ref("camera_sizes")
    config.data.batch_size = config.get_ref("batch_size")
    config.data.seed = config.get_ref("seed")
    return config


def validate_config(config: ml_collections.ConfigDict, mode: str = "train", *, num_devices: int | None = None,
                    process_count: int = 1, check_paths: bool = True, check_data: bool = True) -> None:
    """Raises ValueError naming the first bad key of a training (`mode="train"`) or evaluation config.

    Args:
      config: a configs/*.py config with its overrides.
      mode: "train" (everything train.py reads) or "eval" (eval.py: the eval keys, the checkpoint,
        the processor and, for offline evaluation, the datasets).
      num_devices: the global device count, to check the batch split (a dry run); None leaves that check
        to `training.loop.train`, which runs it once jax.distributed knows the devices.
      process_count: the number of JAX processes (hosts) the global batch is divided among.
      check_paths: whether the datasets must exist already (train.py makes the quick start's
        synthetic dataset after a first check).
      check_data: False skips the data section (a dry run reads no data).
    """
    if mode not in MODES:
        raise ValueError(f"validate_config mode: expected one of {MODES}, got {mode!r}")
    check_config_keys(config, reference_config(), "config", skip=FREE_SECTIONS)
    validate_model_config(config.model)
    validate_processor_config(config.processor)
    _check_across_sections(config)
    if mode == "train":
        validate_training_config(config)
        if num_devices is not None:
            check_device_split(config, num_devices)
        if check_data:
            validate_data_config(config.data, process_count, check_paths=check_paths, where="config.data")
        return
    validate_eval_config(config)
    if config.eval.mode == "sim" and isinstance(config.model.expert.get("horizon"), int):
        check_execution_horizon(config.eval.sim, config.model.expert.horizon)  # again with the policy's (a server's)
    if config.eval.mode == "offline":
        validate_data_config(config.data, process_count, check_paths=check_paths, where="config.data")
    elif not config.eval.policy_server:  # a server's policy checks its prompts itself
        check_prompts_fit(config)


def _check_across_sections(config: ml_collections.ConfigDict) -> None:
    """Tied keys set apart (a config file assigning both) still agree; the ViT's per-image attention has
    one image size to attend in."""
    expert, data, camera_sizes = config.model.expert, config.data, config.processor.camera_sizes
    pairs = [("data.chunk_size", data.chunk_size, "model.expert.horizon", expert.get("horizon")),
             ("data.point_cloud.point_dim", data.point_cloud.point_dim, "model.expert.point_dim",
              expert.get("point_dim")),
             ("data.cameras", tuple(data.cameras), "processor.camera_sizes", tuple(camera_sizes))]
    for derived_key, value, source_key, source in pairs:
        if source is not None and value != source:
            raise ValueError(f"config.{derived_key}={value!r} but config.{source_key} gives {source!r}: "
                             f"set only config.{source_key} (the other follows it)")
    freeze = config.get("freeze")
    if isinstance(freeze, ml_collections.ConfigDict) and not config.model.get("lora_rank"):
        lora = [p for key in ("frozen", "trainable") for p in freeze.get(key, ()) if "lora_" in p]
        if lora:  # the patterns name adapters that rank 0 does not create
            raise ValueError(f"config.model.lora_rank={config.model.get('lora_rank')!r} (no LoRA adapters) but "
                             f"config.freeze names LoRA parameters {lora}: give a rank >= 1 (the `lora` recipe's is "
                             "16), or a recipe without LoRA (configs/pointvla.py:inject_only)")
    sizes = {tuple(size) if size else None for size in camera_sizes.values()}
    if config.model.get("vision_per_image") and (len(sizes) > 1 or None in sizes):
        raise ValueError(f"config.model.vision_per_image=True needs one fixed size for every camera, "
                         f"config.processor.camera_sizes is {dict(camera_sizes)}: give them all the same "
                         "(H, W), or set config.model.vision_per_image=False")


def parse_config_arg(arg: str | None, config_file: str, options: Sequence[str], *, path: str = "",
                     exclusive: Sequence[tuple[str, str]] = ()) -> tuple[set[str], str | None]:
    """The comma-separated argument after a config file's colon (`configs/X.py:EXPORT,option,...`).

    Args:
      arg: what ml_collections passes to `get_config` (None or "" without a colon).
      config_file: the file's name, for the messages (e.g. "configs/sim_2d.py").
      options: the option words the file knows.
      path: what the one item that is not an option means (e.g. "init_checkpoint"); "": the file takes none.
      exclusive: pairs of options that exclude each other.

    Returns:
      (the options given, the path or None). An unknown option, a second path or an excluded pair is a
      ValueError naming the file and what it takes.
    """
    items = [item for item in (arg or "").split(",") if item]
    given = {item for item in items if item in options}
    others = [item for item in items if item not in options]
    if others and not path:
        raise ValueError(f"{config_file}: unknown options {others}; known: {tuple(options)} "
                         f"(comma-separated after the colon)")
    if len(others) > 1:
        raise ValueError(f"{config_file}: one {path} expected, got {others}; the options are {tuple(options)} "
                         f"(comma-separated after the {path})")
    # A bare word that names no file is a misspelt option, not a path (`:inject_only,nonsense`).
    for item in others:
        if not os.path.exists(item) and os.sep not in item and not item.startswith(("~", ".")):
            raise ValueError(f"{config_file}: {item!r} is neither one of its options {tuple(options)} nor an "
                             f"existing {path} (a path not written yet needs a '/', e.g. ./{item})")
    for first, second in exclusive:
        if first in given and second in given:
            raise ValueError(f"{config_file}: `{first}` and `{second}` exclude each other")
    return given, (others[0] if others else None)


def config_from_flag(holder, program: str, verbose: bool = False) -> ml_collections.ConfigDict:
    """`holder.value` (a DEFINE_config_file flag), or SystemExit with one line saying what is wrong with it.

    ml_collections loads the file and applies the --config.KEY=VALUE overrides when the value is first read;
    a missing or failing file and a key the config lacks surface there as tracebacks of its own frames.
    `verbose` lets them through.
    """
    try:
        value = holder.value
        value.keys()  # a file that failed to load is a stand-in whose every attribute raises the error
        return value
    except (AttributeError, KeyError, OSError, ValueError, TypeError) as error:
        if verbose:
            raise
        raise SystemExit(f"{program}: bad config: {_config_flag_problem(error)}") from None


HELP_ARGS = ("-h", "--help", "-?", "--helpshort")


def flags_parser(program: str, *, commands: Sequence[str] = (), summary: str = "", example: str = "",
                 module: str | None = None):
    """A `flags_parser` for absl's `app.run`.

    `--help` (or -h) prints `command_help(...)` and exits 0, before anything else is parsed. An override of a
    key the config lacks and a config file that cannot be loaded, which ml_collections raises while the flags
    are parsed (before main), are one line naming them unless --verbose is given.
    """
    from absl import app, flags

    def parse(argv):
        if any(arg in HELP_ARGS for arg in argv[1:]):
            print(command_help(commands or (program,), summary, example, module))
            raise SystemExit(0)
        verbose = "--verbose" in argv or "--verbose=true" in argv
        try:
            return flags.FLAGS(argv)
        except flags.Error as error:  # a bad flag value, a config file that raised: one line naming the flag
            if verbose:
                return app.parse_flags_with_usage(argv)  # absl's own report, with the config file's traceback
            raise SystemExit(f"{program}: {_flag_error_line(error)}") from None
        except (AttributeError, KeyError, OSError, ValueError, TypeError) as error:
            if verbose:
                raise
            raise SystemExit(f"{program}: bad config: {_config_flag_problem(error)}") from None

    return parse


def _flag_error_line(error: Exception) -> str:
    """One line for absl's flags.Error: the flag as typed and what is wrong with it; for a config file that raised
    while loading (its traceback is in the message), the exception's own line."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    if not lines:
        return f"bad flags: {type(error).__name__}"
    head = lines[0]
    if "Traceback (most recent call last):" in lines:
        kind, sep, message = lines[-1].partition(": ")
        last = message if sep and kind.replace(".", "").isidentifier() else lines[-1]
        flag = head.removeprefix("flag ").split(": ")[0]
        return f"bad config: {last} (in {flag}; --verbose shows the traceback)"
    return "bad flag: " + " ".join(line for line in lines if not line.startswith("Pass --help")).removeprefix("flag ")


def command_help(commands: Sequence[str], summary: str, example: str, module: str | None = None) -> str:
    """The `--help` of a config-file command: a usage line, what it does, its main flags, one example.

    Args:
      commands: the ways to start it (`python train.py`, `pointvla-train`); the first is the usage line's.
      summary: what the command does (a paragraph).
      example: one command line.
      module: the module whose absl flags are listed after --config (None: only --config).
    """
    from absl import flags

    rows = [("--config FILE[:ARG]", "a config file (configs/*.py), with the options it takes after a colon"),
            ("--config.KEY=VALUE", "override one key of the config (repeat for more); a key it lacks is an error")]
    for flag in sorted(flags.FLAGS.flags_by_module_dict().get(module, []) if module else [], key=lambda f: f.name):
        if flag.name != "config":
            default = "" if flag.default in (None, "") else f" (default: {flag.default_as_str.strip(chr(39))})"
            rows.append((f"--{flag.name}", f"{flag.help}{default}"))
    width = max(len(name) for name, _ in rows) + 2
    lines = [f"usage: {commands[0]} --config FILE[:ARG] [--config.KEY=VALUE ...] [flags]"]
    if len(commands) > 1:
        lines.append(f"   or: {' | '.join(commands[1:])} (the same flags)")
    lines += ["", summary.strip(), "", "flags:"]
    lines += [f"  {name.ljust(width)}{text}" for name, text in rows]
    lines += ["", "example:", f"  {example}", "", "--helpfull lists every flag, the libraries' included."]
    return "\n".join(lines)


def _config_flag_problem(error: Exception) -> str:
    """One line for an error ml_collections raised while loading a config file or applying an override."""
    # ml_collections wraps a missing key's KeyError in an AttributeError: str() of either is a repr.
    while isinstance(error, AttributeError | KeyError) and error.args and isinstance(error.args[0], BaseException):
        error = error.args[0]
    keyed = isinstance(error, KeyError) and error.args and isinstance(error.args[0], str)
    text = error.args[0] if keyed else str(error)
    lines = [line.strip() for line in text.strip().splitlines() if line.strip()]
    if isinstance(error, AttributeError | KeyError) and lines and len(lines[0].split()) == 1:
        key = lines[0].strip("\"'")
        given = [arg.split("=")[0] for arg in sys.argv[1:] if arg.startswith("--config.") and key in arg.split("=")[0]]
        suggestion = f" ({' '.join(lines[1:])})" if len(lines) > 1 else ""
        return (f"no config key {key!r} (in {', '.join(given) or 'an override'}){suggestion}: check its spelling "
                "against the config file")
    if isinstance(error, OSError) and lines and "Failed loading config file" in " ".join(lines):
        return f"cannot load the config file: {lines[-1]}"
    return " ".join(lines)
