"""Evaluate an exported checkpoint, offline on held-out RLDS episodes or closed loop in simulation: the main of
`python eval.py` and `pointvla-eval`.

    python eval.py --config configs/sim_2d.py --config.checkpoint=/tmp/pointvla_sim_2d/export \
        --config.num_episodes=20 --config.output_dir=/tmp/eval_2d [--config.eval.mode=offline|sim]

The config is the one the checkpoint was trained with (its processor and data sections say
how observations reach the model) plus the eval keys (`pointvla_jax/eval/config.py`); any key
can be overridden with --config.KEY=VALUE, and a key the config does not have is an error; the
whole config is checked once (pointvla_jax/cli/config.py) before the checkpoint is loaded.
Results: OUTPUT_DIR/offline.json + offline_errors.png, or OUTPUT_DIR/sim.json (+ videos/).
"""

import json
import sys

from absl import app, flags, logging
from ml_collections import config_flags

from pointvla_jax.cli.compilation_cache import enable_compilation_cache
from pointvla_jax.cli.config import validate_config
from pointvla_jax.cli.config_path import add_config_package_to_path
from pointvla_jax.core.tensorflow_env import quiet_tensorflow
from pointvla_jax.eval import evaluate

_CONFIG = config_flags.DEFINE_config_file("config", None, "Path to a configs/*.py file.", lock_config=True)


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    logging.set_verbosity(logging.INFO)
    quiet_tensorflow()  # offline evaluation reads its dataset through TensorFlow
    enable_compilation_cache()  # $POINTVLA_JAX_CACHE_DIR, default ~/.cache/pointvla_jax/jax_cache
    try:
        validate_config(_CONFIG.value, "eval")
    except ValueError as error:  # a config error is the user's to fix: the message, not a traceback
        sys.exit(f"eval.py: bad config: {error}")
    result = evaluate(_CONFIG.value)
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
    app.run(main)


if __name__ == "__main__":
    run()
