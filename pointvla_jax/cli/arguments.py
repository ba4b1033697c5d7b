"""The argparse side of the commands: a bad flag value is refused while the flags are parsed, before any work,
in one line naming the flag (`PROG: error: argument --max_frame_mb: expected a value >= 0, got '-5' (--help
lists the flags)`, exit status 2).

    parser = ArgumentParser(prog="python -m pointvla_jax.serve", ...)
    parser.add_argument("--max_frame_mb", type=non_negative(float), default=64.0)
    parser.add_argument("--port", type=port_number, default=8000)
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


class ArgumentParser(argparse.ArgumentParser):
    """argparse's parser whose errors are one line (no usage block above them); `--help` is unchanged."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (--help lists the flags)\n")


def _number(kind: Callable, text: str):
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected {'an integer' if kind is int else 'a number'}, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def non_negative(kind: Callable = float) -> Callable[[str], float]:
    """An argparse `type`: a finite `kind` (int or float) >= 0."""
    def parse(text: str):
        value = _number(kind, text)
        if value < 0:
            raise argparse.ArgumentTypeError(f"expected a value >= 0, got {text!r}")
        return value

    parse.__name__ = f"non-negative {kind.__name__}"
    return parse


def positive(kind: Callable = int) -> Callable[[str], float]:
    """An argparse `type`: a finite `kind` (int or float) > 0."""
    def parse(text: str):
        value = _number(kind, text)
        if value <= 0:
            raise argparse.ArgumentTypeError(f"expected a value > 0, got {text!r}")
        return value

    parse.__name__ = f"positive {kind.__name__}"
    return parse


def port_number(text: str) -> int:
    """An argparse `type`: a TCP port, 0 (any free one) to 65535."""
    value = _number(int, text)
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port 0..65535, got {text!r}")
    return value
