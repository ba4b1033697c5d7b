"""The main of `python -m pointvla_jax.cli.skip_blocks` and `pointvla-skip-blocks` (the analysis itself:
pointvla_jax/eval/skip_blocks.py, whose docstring gives the flags)."""

from __future__ import annotations

import os

from absl import app, flags
from absl import logging as absl_logging
from ml_collections import config_flags

from pointvla_jax.cli.compilation_cache import enable_compilation_cache
from pointvla_jax.cli.config import config_from_flag, flags_parser
from pointvla_jax.cli.config_path import add_config_package_to_path
from pointvla_jax.cli.output_dir import claim_output_dir
from pointvla_jax.eval.skip_blocks import METRICS, SKIP_FILE, SKIP_PLOT, run_analysis

HELP_SUMMARY = """Skip-block analysis (paper section 3.3): scores the trained 2D expert with each block, then runs of
consecutive blocks, left out, and recommends the blocks PointVLA injects point features into. Writes
OUTPUT_DIR/skip_blocks.json and skip_blocks.png; an OUTPUT_DIR holding them is refused unless
--config.overwrite=true. The rule and the metrics: pointvla_jax/eval/skip_blocks.py, docs/evaluation.md."""
HELP_EXAMPLE = ("pointvla-skip-blocks --config configs/sim_2d.py --checkpoint /tmp/pointvla_sim_2d/export "
                "--output_dir /tmp/skip_2d")


def _main(argv) -> None:
    if len(argv) > 1:
        raise SystemExit(f"unexpected arguments: {argv[1:]}")
    absl_logging.set_verbosity(absl_logging.INFO)
    enable_compilation_cache()  # as train.py and eval.py: a rerun loads its executables from disk
    values = flags.FLAGS
    config = config_from_flag(flags.FLAGS["config"], "skip_blocks")  # a typo or a missing file: one line
    with config.unlocked():
        if values.checkpoint:
            config.checkpoint = values.checkpoint
        if values.output_dir:
            config.output_dir = values.output_dir
    # One analysis per output directory, held until it is written; a directory holding one (or held by another
    # run) is refused before a block is scored.
    with claim_output_dir(config.output_dir, "skip_blocks", (SKIP_FILE, SKIP_PLOT), config.overwrite):
        result = run_analysis(config, values.metric, values.max_consecutive, values.tolerance, values.slack,
                              values.start_block)
    if not result["start_found"]:
        print(f"no block is skippable within the tolerance; the least harmful is block {result['start_block']}")
    print(f"critical prefix: blocks {result['critical_prefix']}; threshold {result['threshold']:.5g} "
          f"(baseline {result['baseline']['error']:.5g})")
    blocks = tuple(result["recommended_inject_blocks"])
    print(f'recommended inject_blocks: --config.model.expert.inject_blocks="{blocks}"')
    print(f"wrote {os.path.join(config.output_dir, SKIP_FILE)} and {SKIP_PLOT}")


def _define_flags() -> None:

    config_flags.DEFINE_config_file("config", None, "The checkpoint's training config (configs/*.py).",
                                    lock_config=True)
    flags.DEFINE_string("checkpoint", "", "Export directory (overrides config.checkpoint).")
    flags.DEFINE_string("output_dir", "", "Where the JSON and PNG go (overrides config.output_dir).")
    flags.DEFINE_enum("metric", "offline", list(METRICS), "offline action error or closed-loop failure rate.")
    flags.DEFINE_integer("max_consecutive", 5, "K: the longest run of consecutive skipped blocks scored.")
    flags.DEFINE_float("tolerance", None, "Skippable: error <= tolerance * baseline + slack.")
    flags.DEFINE_float("slack", None, "See --tolerance.")
    flags.DEFINE_integer("start_block", None, "First block of the consecutive runs (default: the rule's).")
    flags.mark_flags_as_required(["config"])


def run() -> None:
    """The console entry point: defines and parses the flags, then `_main`."""
    add_config_package_to_path()  # `from configs import …` in the config file, as `python train.py` finds it
    _define_flags()
    app.run(_main, flags_parser=flags_parser("skip_blocks", commands=("pointvla-skip-blocks",
                                                                      "python -m pointvla_jax.cli.skip_blocks"),
                                             summary=HELP_SUMMARY, example=HELP_EXAMPLE, module=__name__))


if __name__ == "__main__":
    run()
