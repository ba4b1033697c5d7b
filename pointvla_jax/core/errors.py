"""Errors more than one layer raises, defined below all of them (convert and policy both raise these)."""


class CheckpointError(ValueError):
    """A checkpoint that cannot be read: missing or unexpected tensors, wrong shapes, a directory of another
    kind, an output that would overwrite something else."""
