"""Evaluate an exported checkpoint, offline on held-out RLDS episodes or closed loop in simulation: the main of
`python eval.py` and `pointvla-eval`.

    python eval.py --config configs/sim_2d.py --config.checkpoint=/tmp/pointvla_sim_2d/export \
        --config.num_episodes=20 --config.output_dir=/tmp/eval_2d [--config.eval.mode=offline|sim]

The config is the one the checkpoint was trained with (its processor and data sections say
how observations reach the model) plus the eval keys (`pointvla_jax/eval/config.py`); any key
can be overridden with --config.KEY=VALUE, and a key the config does not have is an error; the
whole config is checked once (pointvla_jax/cli/config.py) before the checkpoint is loaded.
Results: OUTPUT_DIR/offline.json + offline_errors.png, or OUTPUT_DIR/sim.json (+ videos/). The run holds
OUTPUT_DIR's lock until they are written; an OUTPUT_DIR that already holds this mode's results is refused (nothing
in it changes) unless --config.overwrite=true.
"""

import json
import sys

from absl import app, flags, logging
from ml_collections import config_flags

from pointvla_jax.cli.compilation_cache import enable_compilation_cache
from pointvla_jax.cli.config import config_from_flag, flags_parser, validate_config
from pointvla_jax.cli.config_path import add_config_package_to_path
from pointvla_jax.cli.output_dir import claim_output_dir
from pointvla_jax.core.tensorflow_env import quiet_tensorflow
from pointvla_jax.eval import evaluate
from pointvla_jax.eval.config import RESULT_PATTERNS
from pointvla_jax.eval.offline import adopt_export_preprocessing

_CONFIG = config_flags.DEFINE_config_file("config", None, "Path to a configs/*.py file.", lock_config=True)
_VERBOSE = flags.DEFINE_bool("verbose", False, "Show the traceback of an error instead of its one line.")
HELP_SUMMARY = """Evaluates an export (config.checkpoint) with the config it was trained with: offline action error on
held-out RLDS episodes (--config.eval.mode=offline: OUTPUT_DIR/offline.json, offline_errors.png) or closed loop
in simulation (sim, the default: OUTPUT_DIR/sim.json, videos/). An output directory that already holds results
is refused unless --config.overwrite=true."""
HELP_EXAMPLE = ("python eval.py --config configs/sim_2d.py --config.checkpoint=/tmp/pointvla_sim_2d/export "
                "--config.num_episodes=20 --config.output_dir=/tmp/eval_2d")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    logging.set_verbosity(logging.INFO)
    quiet_tensorflow()  # offline evaluation reads its dataset through TensorFlow
    enable_compilation_cache()  # $POINTVLA_JAX_CACHE_DIR, default ~/.cache/pointvla_jax/jax_cache
    config_from_flag(_CONFIG, "eval.py", _VERBOSE.value)  # a typo or a missing file: one line
    try:
        validate_config(_CONFIG.value, "eval")
        if _CONFIG.value.eval.mode == "offline":  # the export's preprocessing; a disagreeing flag is refused
            adopt_export_preprocessing(_CONFIG.value, config_flags.get_override_values(flags.FLAGS["config"]))
    except ValueError as error:  # a config error is the user's to fix: the message, not a traceback
        if _VERBOSE.value:
            raise
        sys.exit(f"eval.py: bad config: {error}")
    # One evaluation per output directory, held until the results are written; a directory holding results (or
    # held by another run) is refused before the checkpoint is loaded.
    config = _CONFIG.value
    try:
        with claim_output_dir(config.output_dir, "eval.py", RESULT_PATTERNS[config.eval.mode], config.overwrite):
            result = evaluate(config)
    except (ValueError, FileNotFoundError, ConnectionError) as error:  # a path, an export, a server: one line
        if _VERBOSE.value:
            raise
        sys.exit(f"eval.py: {error} (--verbose shows where)")
    if result["mode"] == "sim":
        summary = {name: {k: v for k, v in scene.items() if k != "episodes"}
                   for name, scene in result["scenes"].items()}
    else:
        summary = {k: result[k] for k in ("num_samples", "mse", "mse_normalized")}
    print(json.dumps(summary, indent=1))
    logging.info("wrote %s", result["json"])


def run() -> None:
    """The console entry point: parses the flags, then `main`."""
    add_config_package_to_path()  # `from configs import …` in the config file, as `python train.py` finds it
    flags.mark_flags_as_required(["config"])
    app.run(main, flags_parser=flags_parser("eval.py", commands=("python eval.py", "pointvla-eval"),
                                            summary=HELP_SUMMARY, example=HELP_EXAMPLE, module=__name__))


if __name__ == "__main__":
    run()
