"""`pointvla-data COMMAND ...`: the dataset tools under one command.

    pointvla-data convert-hdf5 --input DIR_OF_HDF5 --output DIR [--name NAME] ...
    pointvla-data convert-lerobot --input LEROBOT_ROOT --output DIR --name NAME ...
    pointvla-data inspect DIR/NAME/1.0.0 [--episode 0] [--step 0] [--output sample.png]
    pointvla-data synthetic --output DIR            # the quick start's synthetic task

Each command is the main of its module (`python -m pointvla_jax.data.convert_hdf5 ...` is the same);
`pointvla-data COMMAND --help` lists its flags.
"""

from __future__ import annotations

import importlib
import sys

SUMMARY = ("The dataset tools: convert HDF5 (ACT / DexVLA) or LeRobot recordings into the RLDS datasets train.py "
           "reads,\ninspect one (shapes, statistics, a sample image), or write the quick start's synthetic task.")
EXAMPLE = "pointvla-data convert-hdf5 --input /data/aloha_hdf5 --output /data/rlds --name aloha_lift"
# command → the module whose main it runs
COMMANDS = {
    "convert-hdf5": "pointvla_jax.data.convert_hdf5",
    "convert-lerobot": "pointvla_jax.data.convert_lerobot",
    "inspect": "pointvla_jax.data.inspect",
    "synthetic": "pointvla_jax.data.synthetic",
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        usage = (f"usage: pointvla-data {{{','.join(COMMANDS)}}} ...\n\n{SUMMARY}\n\n"
                 f"{__doc__.split(chr(10) + chr(10))[1]}\n\nexample:\n  {EXAMPLE}\n\n"
                 "pointvla-data COMMAND --help lists the command's flags.")
        if argv and argv[0] not in ("-h", "--help"):
            print(f"pointvla-data: unknown command {argv[0]!r}; expected one of {list(COMMANDS)}\n", file=sys.stderr)
            print(usage, file=sys.stderr)
            return 2
        print(usage)
        return 0 if argv else 2
    command, rest = argv[0], argv[1:]
    module = importlib.import_module(COMMANDS[command])
    sys.argv = [f"pointvla-data {command}", *rest]  # argparse's usage line names the command
    return module.main(rest) or 0


if __name__ == "__main__":
    sys.exit(main())
