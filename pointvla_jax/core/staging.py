"""Staging folders: write a directory beside its destination, swap it in when complete, clean up after kills.

A writer stages into PARENT/.NAME-TAG.staging-PID-RANDOM (PARENT is the destination's
parent, so the final rename stays on one filesystem) and moves it into place only once
complete; a killed writer leaves its staging folder behind, and the next writer of the
same NAME-TAG removes those whose process no longer runs (and no other folder).
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile

STAGING_MARK = ".staging-"


def staging_prefix(name: str, tag: str, pid: int | None = None) -> str:
    """The prefix of NAME-TAG's staging folders (of process `pid`, this one by default)."""
    return f".{name}-{tag}{STAGING_MARK}{os.getpid() if pid is None else pid}-"


def make_staging_dir(parent: str, name: str, tag: str) -> str:
    """A fresh staging folder for NAME-TAG under `parent`, after removing stale ones."""
    os.makedirs(parent, exist_ok=True)
    remove_stale_staging(parent, name, tag)
    return tempfile.mkdtemp(prefix=staging_prefix(name, tag), dir=parent)


def remove_stale_staging(parent: str, name: str, tag: str) -> list[str]:
    """Removes the staging folders of NAME-TAG left by killed writers; returns them.

    Only folders named by this module's pattern whose process no longer runs on this
    machine are touched, so a writer running beside this one keeps its own.
    """
    removed = []
    pattern = re.escape(f".{name}-{tag}{STAGING_MARK}") + r"(\d+)-[A-Za-z0-9_]+"
    for entry in sorted(os.listdir(parent)) if os.path.isdir(parent) else ():
        match = re.fullmatch(pattern, entry)
        path = os.path.join(parent, entry)
        if match and os.path.isdir(path) and not _process_alive(int(match.group(1))):
            shutil.rmtree(path, ignore_errors=True)
            removed.append(path)
    return removed


def replace_directory(staged: str, final: str) -> None:
    """Moves the complete directory `staged` to `final`, replacing what is there.

    An existing `final` is first renamed aside and removed only after the move, so at
    every moment either the old or the new directory is complete on disk.
    """
    os.makedirs(os.path.dirname(os.path.abspath(final)), exist_ok=True)
    if not os.path.exists(final):
        os.replace(staged, final)
        return
    aside = tempfile.mkdtemp(prefix=f".{os.path.basename(final)}.replaced-", dir=os.path.dirname(final))
    old = os.path.join(aside, "old")
    os.replace(final, old)
    try:
        os.replace(staged, final)
    except OSError:
        os.replace(old, final)  # put the old one back
        raise
    finally:
        shutil.rmtree(aside, ignore_errors=True)


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process: alive
        return True
    return True
