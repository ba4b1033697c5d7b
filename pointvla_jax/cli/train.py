"""Train PointVLA (or its 2D DexVLA baseline) from a config file: the main of `python train.py` and `pointvla-train`.

    python train.py --config configs/tiny.py      # or: pointvla-train --config configs/tiny.py

Any config key can be overridden with --config.KEY=VALUE; a key the config does not
have is an error naming it, and the whole config is checked once (pointvla_jax/cli/config.py)
before any data is read. Checkpoints, statistics, logs, TensorBoard events and the
final export go to config.workdir; a run restarted on the same workdir resumes (or
extends, with a larger num_steps). Exit status: 0 finished (or stop_after_steps
reached), 1 an error, 143 stopped by SIGTERM with a checkpoint saved (rerun to resume).
--verbose also shows the libraries' INFO logs (orbax, tfds, absl).

A config whose one dataset has no path (configs/tiny.py) trains on the synthetic task of
pointvla_jax/data/synthetic.py, which it writes to WORKDIR/synthetic_data first (once).
"""

import logging
import os
import sys

from pointvla_jax.core.tensorflow_env import quiet_tensorflow

quiet_tensorflow()  # before TensorFlow is first imported

import jax  # noqa: E402
from absl import app, flags  # noqa: E402
from ml_collections import config_flags  # noqa: E402

from pointvla_jax.cli.compilation_cache import enable_compilation_cache  # noqa: E402
from pointvla_jax.cli.config import config_from_flag, flags_parser, validate_config  # noqa: E402
from pointvla_jax.cli.config_path import add_config_package_to_path  # noqa: E402
from pointvla_jax.training import distributed  # noqa: E402

_CONFIG = config_flags.DEFINE_config_file("config", None, "Path to a configs/*.py file.", lock_config=True)
_VERBOSE = flags.DEFINE_bool("verbose", False, "Also log the libraries' INFO lines (orbax, tfds, absl).")
SYNTHETIC_DIR = "synthetic_data"
HELP_SUMMARY = """Trains PointVLA (or its 2D DexVLA baseline) as the config file says. Checkpoints, statistics, logs and
the final export go to config.workdir; a rerun on the same workdir resumes it. A config without a dataset
(configs/tiny.py) trains on a synthetic task. Exit status: 0 done, 1 an error, 143 stopped by SIGTERM with a
checkpoint saved (rerun to resume). `--config.dry_run=true` compiles one step and reports its memory instead."""
HELP_EXAMPLE = "python train.py --config configs/tiny.py --config.workdir=/tmp/pointvla_tiny --config.num_steps=200"
logger = logging.getLogger("pointvla_jax.train")


def synthetic_dataset_path(config) -> str | None:
    """WORKDIR/synthetic_data/NAME/VERSION when the config names no dataset (the quick start), else None."""
    from pointvla_jax.data.synthetic import CAMERAS, NAME

    datasets = config.data.datasets
    if len(datasets) != 1 or next(iter(datasets.values())).path:
        return None
    name = next(iter(datasets.keys()))
    missing = sorted(set(config.data.cameras) - set(CAMERAS))
    if missing:
        raise ValueError(f"config.data.datasets.{name}.path: empty, and the synthetic quick-start dataset has no "
                         f"cameras {missing} (it has {list(CAMERAS)}); pass "
                         f"--config.data.datasets.{name}.path=NAME/VERSION (an RLDS dataset folder)")
    return os.path.join(os.path.abspath(config.workdir), SYNTHETIC_DIR, NAME, "1.0.0")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    from pointvla_jax.training.loop import configure_logging

    configure_logging(_VERBOSE.value)
    enable_compilation_cache()  # $POINTVLA_JAX_CACHE_DIR, default ~/.cache/pointvla_jax/jax_cache
    config = config_from_flag(_CONFIG, "train.py", _VERBOSE.value)  # a typo or missing file: one line
    if config.dry_run:
        from pointvla_jax.training.dry_run_flags import prefers_memory_scheduler, set_cpu_dry_run_flags

        # Before jax.distributed (or anything else) starts a backend: XLA reads XLA_FLAGS once.
        added = set_cpu_dry_run_flags(os.environ, memory_scheduler=prefers_memory_scheduler(config))
        if added:
            logger.info("dry run on CPU: added to XLA_FLAGS %s (set them to other values to override)",
                        " ".join(added))
    try:  # before anything touches a device; bad JAX_* variables stop here
        distributed.initialize_from_environment()
    except ValueError as error:
        sys.exit(f"train.py: {error}")
    if config.dry_run:  # shapes only: no dataset is read or written
        try:
            validate_config(config, "train", num_devices=jax.device_count(), check_data=False)
        except ValueError as error:
            sys.exit(f"train.py: bad config: {error}")
        from pointvla_jax.training.dry_run import dry_run, fit_message

        try:
            report = dry_run(config)
        except ValueError as error:  # what only the model's shapes tell (a freeze pattern, a mesh): one line
            if _VERBOSE.value:
                raise
            sys.exit(f"train.py: dry run: {error} (--verbose shows where)")
        if report.get("fits") and not report["fits"]["fits"]:  # the report is written; the plan is refused
            sys.exit(f"train.py: dry run: config.device_memory_gib={report['fits']['device_memory_gib']:g}: the "
                     f"train step {fit_message(report['fits'], report['per_device_bytes']['total'])}")
        return
    try:
        synthetic = synthetic_dataset_path(config)
    except ValueError as error:
        sys.exit(f"train.py: bad config: {error}")
    if synthetic:
        config.data.datasets[next(iter(config.data.datasets.keys()))].path = synthetic
    # Everything but the device count (train() checks that after starting jax.distributed) and, for the
    # quick start, the dataset that is not written yet.
    try:
        validate_config(config, "train", check_paths=not synthetic or os.path.isdir(synthetic))
    except ValueError as error:  # a config error is the user's to fix: the message, not a traceback
        sys.exit(f"train.py: bad config: {error}")
    # After the config's checks (a refused config creates no workdir), before the quick start's dataset is
    # written into the workdir and before anything in it is read.
    lock = _lock_workdir(config.workdir)
    if synthetic and not os.path.isdir(synthetic):
        from pointvla_jax.data.synthetic import write_synthetic_dataset

        logger.info("no dataset named (config.data.datasets.*.path): writing the synthetic task to %s", synthetic)
        write_synthetic_dataset(os.path.dirname(os.path.dirname(synthetic)))
    elif synthetic:
        logger.info("no dataset named: training on the synthetic task in %s", synthetic)

    from pointvla_jax.core.errors import DiskFullError
    from pointvla_jax.training.checkpoints import CheckpointDamagedError, CheckpointMismatchError
    from pointvla_jax.training.dry_run import MemoryPlanError
    from pointvla_jax.training.loop import PREEMPTED_EXIT_CODE, NonFiniteLossError, train
    from pointvla_jax.training.workdir import WorkdirMismatchError

    try:
        result = train(config, lock=lock)
    except (WorkdirMismatchError, CheckpointMismatchError, CheckpointDamagedError, NonFiniteLossError,
            MemoryPlanError, PermissionError, DiskFullError) as error:
        if _VERBOSE.value and isinstance(error, CheckpointDamagedError | DiskFullError):
            raise
        if isinstance(error, DiskFullError):
            _exit_after_disk_full(f"error: {error}")
        sys.exit(f"error: {error}")  # the message says what to do; a traceback would only hide it
    except ValueError as error:  # the user's to fix (the device split, a dataset's shapes): one line
        if _VERBOSE.value:
            raise
        sys.exit(f"error: {error} (--verbose shows where)")
    except Exception as error:  # a full disk anywhere else (the metrics log, TensorBoard's events): one line
        from pointvla_jax.core.errors import disk_full_cause
        from pointvla_jax.training.checkpoints import committed_steps

        cause = disk_full_cause(error)
        if cause is None or _VERBOSE.value:
            raise
        steps = committed_steps(os.path.join(os.path.abspath(config.workdir), "checkpoints"))
        last = f"the last good checkpoint is step {steps[-1]}" if steps else "no checkpoint was committed"
        _exit_after_disk_full(f"error: no space left on device while writing into {os.path.abspath(config.workdir)} "
                              f"({cause}); {last}: free space, then rerun the same command to resume")
    if result["status"] == "preempted":
        sys.exit(PREEMPTED_EXIT_CODE)


def _exit_after_disk_full(message: str) -> None:
    """Exits 1 with `message` as the last line of stderr: after a full disk, TensorStore's writes still in flight
    report orbax's closed event loop while the interpreter shuts down (a traceback each, after the message), so
    stderr is closed once the message is out. --verbose keeps them (the error is raised instead)."""
    print(message, file=sys.stderr, flush=True)
    sys.stdout.flush()
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stderr.fileno())
    sys.exit(1)


def _lock_workdir(workdir: str):
    """Process 0 takes the workdir's lock (held until exit) or exits naming the run that holds it; None on the
    other processes, which write nothing into the workdir."""
    from pointvla_jax.core.run_lock import DirectoryBusyError, DirectoryLock
    from pointvla_jax.training.workdir import check_writable

    if jax.process_index() != 0:
        return None
    try:
        check_writable(os.path.abspath(workdir))
        return DirectoryLock.for_workdir(workdir, "train.py").acquire()
    except (DirectoryBusyError, PermissionError) as error:
        sys.exit(f"error: {error}")


def run() -> None:
    """The console entry point: parses the flags, then `main`."""
    add_config_package_to_path()  # `from configs import …` in the config file, as `python train.py` finds it
    flags.mark_flags_as_required(["config"])
    app.run(main, flags_parser=flags_parser("train.py", commands=("python train.py", "pointvla-train"),
                                            summary=HELP_SUMMARY, example=HELP_EXAMPLE, module=__name__))


if __name__ == "__main__":
    run()
