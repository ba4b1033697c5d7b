"""The main of `python -m pointvla_jax.cli.learning_curve` and `pointvla-learning-curve` (the tool itself:
pointvla_jax/eval/learning_curve.py, whose docstring gives the flags)."""

from __future__ import annotations

import os

from absl import app, flags
from absl import logging as absl_logging
from ml_collections import config_flags

from pointvla_jax.cli.compilation_cache import enable_compilation_cache
from pointvla_jax.cli.config import config_from_flag, flags_parser, validate_config
from pointvla_jax.cli.config_path import add_config_package_to_path
from pointvla_jax.cli.output_dir import claim_output_dir
from pointvla_jax.eval.learning_curve import CURVE_FILE, CURVE_PLOT, run_learning_curve, step_exports

HELP_SUMMARY = """Closed-loop success against training steps: evaluates every step_N export of a run (trained with
--config.export.every=N) in the simulator into OUTPUT_DIR/step_N/sim.json, then writes learning_curve.json and
learning_curve.png. A step already evaluated in OUTPUT_DIR is kept (a rerun evaluates only the new exports);
--config.overwrite=true evaluates every step again."""
HELP_EXAMPLE = ("pointvla-learning-curve --config configs/sim_2d.py:top --exports /tmp/pointvla_sim_2d/exports "
                "--output_dir /tmp/sim_curve")


def _main(argv) -> None:
    if len(argv) > 1:
        raise SystemExit(f"unexpected arguments: {argv[1:]}")
    absl_logging.set_verbosity(absl_logging.INFO)
    enable_compilation_cache()
    values = flags.FLAGS
    config = config_from_flag(flags.FLAGS["config"], "learning_curve")  # a typo or a missing file: one line
    first_export = next(iter(step_exports(values.exports).values()))
    with config.unlocked():
        config.eval.mode = "sim"
        config.output_dir = values.output_dir or config.output_dir
        config.checkpoint = first_export  # validated like eval.py's; each step's export replaces it
    try:
        validate_config(config, "eval")
    except ValueError as error:
        raise SystemExit(f"learning_curve: bad config: {error}") from None
    # One curve per output directory, held until it is written: a second one is refused before it rolls out an
    # episode. Its results are kept by design (a rerun evaluates only new steps): nothing is refused for them.
    with claim_output_dir(config.output_dir, "learning_curve", (), config.overwrite):
        result = run_learning_curve(config, values.exports, config.output_dir, overwrite=config.overwrite)
    for scene, rows in result["scenes"].items():
        points = ", ".join(f"{step}: {row['successes']}/{row['num_episodes']} ({row['average_stages_completed']:.2f} "
                           "stages)" for step, row in zip(result["steps"], rows))
        print(f"{scene}: {points}")
    print(f"wrote {os.path.join(config.output_dir, CURVE_FILE)} and {CURVE_PLOT}")


def _define_flags() -> None:

    config_flags.DEFINE_config_file("config", None, "The run's training config (configs/*.py) with eval keys.",
                                    lock_config=True)
    flags.DEFINE_string("exports", None, "WORKDIR/exports of a run trained with --config.export.every=N.")
    flags.DEFINE_string("output_dir", "", "Where step_N/sim.json and the curve go (overrides config.output_dir).")
    flags.mark_flags_as_required(["config", "exports"])


def run() -> None:
    """The console entry point: defines and parses the flags, then `_main`."""
    add_config_package_to_path()  # `from configs import …` in the config file, as `python train.py` finds it
    _define_flags()
    app.run(_main, flags_parser=flags_parser("learning_curve", commands=("pointvla-learning-curve",
                                                                         "python -m pointvla_jax.cli.learning_curve"),
                                             summary=HELP_SUMMARY, example=HELP_EXAMPLE, module=__name__))


if __name__ == "__main__":
    run()
