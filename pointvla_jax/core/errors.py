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
