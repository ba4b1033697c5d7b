"""The output directory of an evaluation tool (eval.py, skip_blocks, learning_curve): written once, by one run.

    with claim_output_dir(config.output_dir, "eval.py", ("sim.json", "delay_*"), config.overwrite):
        ...  # the whole run: the directory's lock is held until the block ends

A directory that already holds one of the tool's results is refused before anything is written into it (not
even its lock file), unless `overwrite`; a directory another run holds is refused as `train.py` refuses a busy
workdir. The lock is held for the whole run: two runs into one directory never both write.
"""

from __future__ import annotations

import contextlib
import fnmatch
import os
from collections.abc import Iterator, Sequence

from pointvla_jax.core.run_lock import DirectoryLock, lock_or_exit


def existing_results(directory: str, patterns: Sequence[str]) -> list[str]:
    """The entries of `directory` whose names match one of the fnmatch `patterns`, sorted ([] if it is absent)."""
    try:
        names = os.listdir(directory)
    except (FileNotFoundError, NotADirectoryError):
        return []
    return sorted(name for name in names if any(fnmatch.fnmatch(name, pattern) for pattern in patterns))


def _refuse_results(directory: str, program: str, patterns: Sequence[str]) -> None:
    found = existing_results(directory, patterns)
    if found:
        shown = ", ".join(found[:4]) + (f" and {len(found) - 4} more" if len(found) > 4 else "")
        raise SystemExit(f"{program}: {os.path.abspath(directory)} already holds results ({shown}); pass another "
                         "--config.output_dir, or --config.overwrite=true to replace them")


@contextlib.contextmanager
def claim_output_dir(directory: str, program: str, patterns: Sequence[str], overwrite: bool) -> Iterator[DirectoryLock]:
    """Holds `directory`'s lock for the `with` block, or exits with one line `PROGRAM: ...` naming what is there.

    Args:
      directory: the output directory (created, with its `.lock`, when the run is not refused).
      program: the command's name, for the messages.
      patterns: the names (fnmatch patterns) of the results the tool writes into `directory`.
      overwrite: replace existing results instead of refusing them.
    """
    if not overwrite:  # before the lock: a refused run leaves the directory as it was
        _refuse_results(directory, program, patterns)
    lock = lock_or_exit(DirectoryLock.for_workdir(directory, program), program)
    try:
        if not overwrite:  # a run that ended between the first look and the lock
            _refuse_results(directory, program, patterns)
        yield lock
    finally:
        lock.release()
