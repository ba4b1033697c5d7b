"""Train PointVLA (or its 2D DexVLA baseline) from a config file.

    python train.py --config configs/tiny.py --config.workdir=/tmp/pointvla_tiny \
        --config.data.datasets.main.path=/tmp/pointvla_data/synthetic_lift/1.0.0

Any config key can be overridden with --config.KEY=VALUE; a key the config does not
have is an error naming it. Checkpoints, statistics, logs, TensorBoard events and the
final export go to config.workdir; a run restarted on the same workdir resumes (or
extends, with a larger num_steps). Exit status: 0 finished (or stop_after_steps
reached), 1 an error, 143 stopped by SIGTERM with a checkpoint saved (rerun to resume).
--verbose also shows the libraries' INFO logs (orbax, tfds, absl).
"""

import os
import sys

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")  # before TensorFlow is first imported

from absl import app, flags  # noqa: E402
from ml_collections import config_flags  # noqa: E402

from pointvla_jax.training.checkpoints import CheckpointMismatchError  # noqa: E402
from pointvla_jax.training.loop import PREEMPTED_EXIT_CODE, NonFiniteLossError, configure_logging, train  # noqa: E402
from pointvla_jax.training.workdir import WorkdirMismatchError  # noqa: E402

_CONFIG = config_flags.DEFINE_config_file("config", None, "Path to a configs/*.py file.", lock_config=True)
_VERBOSE = flags.DEFINE_bool("verbose", False, "Also log the libraries' INFO lines (orbax, tfds, absl).")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    configure_logging(_VERBOSE.value)
    try:
        result = train(_CONFIG.value)
    except (WorkdirMismatchError, CheckpointMismatchError, NonFiniteLossError, PermissionError) as error:
        sys.exit(f"error: {error}")
    if result["status"] == "preempted":
        sys.exit(PREEMPTED_EXIT_CODE)


if __name__ == "__main__":
    flags.mark_flags_as_required(["config"])
    app.run(main)
