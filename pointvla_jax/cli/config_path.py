"""Config files that import their siblings (`from configs import pointvla`), run from any entry point.

`python train.py` puts the repository root on `sys.path` (the script's folder) and `python -m …` the
current folder; a console script (`pointvla-train`) puts neither. The CLIs' `run()` therefore add the
folder that holds the config file's own folder, as `python train.py` would for the project's configs.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence


def config_file_arg(argv: Sequence[str]) -> str | None:
    """The file of `--config PATH[:OPTIONS]` or `--config=PATH[:OPTIONS]` in argv, or None."""
    for i, arg in enumerate(argv):
        if arg.startswith("--config="):
            value = arg.split("=", 1)[1]
        elif arg == "--config" and i + 1 < len(argv):
            value = argv[i + 1]
        else:
            continue
        return value.split(":", 1)[0]
    return None


def add_config_package_to_path(argv: Sequence[str] | None = None, path: list[str] | None = None) -> str | None:
    """Puts the parent of the config file's folder first on `path` (default `sys.path`); returns it, or None."""
    argv = sys.argv if argv is None else argv
    path = sys.path if path is None else path
    config_file = config_file_arg(argv)
    if config_file is None:
        return None
    root = os.path.dirname(os.path.dirname(os.path.abspath(config_file)))
    if root not in path:
        path.insert(0, root)
    return root
