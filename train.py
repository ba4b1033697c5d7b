"""Train PointVLA (or its 2D DexVLA baseline) from a config file.

    python train.py --config configs/tiny.py --config.workdir=/tmp/pointvla_tiny \
        --config.data.datasets.main.path=/tmp/pointvla_data/synthetic_lift/1.0.0

Any config key can be overridden with --config.KEY=VALUE; a key the config does not
have is an error naming it. Checkpoints, statistics, logs, TensorBoard events and the
final export go to config.workdir; a run restarted on the same workdir resumes.
"""

import sys

from absl import app, flags, logging
from ml_collections import config_flags

from pointvla_jax.training import distributed

_CONFIG = config_flags.DEFINE_config_file("config", None, "Path to a configs/*.py file.", lock_config=True)


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    logging.set_verbosity(logging.INFO)
    try:  # before anything touches a device; bad JAX_* variables stop here
        distributed.initialize_from_environment()
    except ValueError as error:
        sys.exit(f"train.py: {error}")
    if _CONFIG.value.dry_run:
        from pointvla_jax.training.dry_run import dry_run

        dry_run(_CONFIG.value)
        return
    from pointvla_jax.training.loop import train

    result = train(_CONFIG.value)
    logging.info("done at step %d; workdir %s; export %s", result["step"], result["workdir"], result["export"])


if __name__ == "__main__":
    flags.mark_flags_as_required(["config"])
    app.run(main)
