"""Errors more than one layer raises, defined below all of them (convert and policy both raise these)."""


class CheckpointError(ValueError):
    """A checkpoint that cannot be read: missing or unexpected tensors, wrong shapes, a directory of another
    kind, an output that would overwrite something else."""


def training_workdir_hint(directory: str) -> str:
    """'; it looks like a training workdir: its export is DIR/export' for a directory train.py wrote (it has
    `checkpoints/` or `export/`), else ''. Said where an export or converted checkpoint was expected."""
    import os

    export = os.path.join(directory, "export")
    if not os.path.isdir(os.path.join(directory, "checkpoints")) and not os.path.isdir(export):
        return ""
    if os.path.isdir(export):
        return f"; it looks like a training workdir: its export is {export}"
    return "; it looks like a training workdir without an export yet (train.py writes WORKDIR/export at the end)"


class DiskFullError(OSError):
    """A write that ran out of space (ENOSPC, or orbax/TensorStore's RESOURCE_EXHAUSTED for it). Its message
    is one line: what was being written, the space it needed (when known) and free, and what is intact."""


_DISK_FULL_WORDS = ("No space left on device", "RESOURCE_EXHAUSTED", "[Errno 28]", "Disk quota exceeded")


def disk_full_cause(error: BaseException) -> str | None:
    """The first line of the ENOSPC (or EDQUOT) error inside `error` (its causes, contexts and exception
    groups followed), or None when `error` is not a full disk.

    orbax reports TensorStore's write failures as ValueError/RuntimeError texts with RESOURCE_EXHAUSTED,
    often wrapped in further errors of its async machinery; Python's own writes raise OSError(ENOSPC).
    """
    import errno
    import re

    seen, pending = set(), [error]
    while pending:
        current = pending.pop()
        if current is None or id(current) in seen:
            continue
        seen.add(id(current))
        if isinstance(current, OSError) and current.errno in (errno.ENOSPC, errno.EDQUOT):
            return f"[Errno {current.errno}] {current.strerror}"
        text = str(current)
        if any(word in text for word in _DISK_FULL_WORDS):
            # TensorStore's text names its OCDBT temporary files; the byte count is what helps.
            written = re.search(r"Failed to write (\d+) bytes", text)
            reason = "Disk quota exceeded" if "Disk quota exceeded" in text else "No space left on device"
            return reason + (f" (writing {int(written.group(1)) / 1e6:.1f} MB)" if written else "")
        pending += [current.__cause__, current.__context__, *getattr(current, "exceptions", ())]
    return None


def space_report(directory: str, needed_bytes: int | None = None) -> str:
    """'it needs up to 12.3 MB, 0.2 MB free' (the uncompressed size; the free part alone when it is unknown)."""
    import os
    import shutil

    probe = directory
    while probe and not os.path.exists(probe):  # the directory may not exist (yet, or any longer)
        probe = os.path.dirname(probe)
    try:
        free = f"{shutil.disk_usage(probe or '/').free / 1e6:.1f} MB free"
    except OSError:
        free = "free space unknown"
    return f"it needs up to {needed_bytes / 1e6:.1f} MB, {free}" if needed_bytes else free
