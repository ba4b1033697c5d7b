"""What a run writes of its metrics: records in WORKDIR/metrics.jsonl, TensorBoard scalars, and
WORKDIR/loss_curves.png; only process 0 writes.

A record is {"step", "split" ("train" or "val"), metric: float, ...}, one JSON object per line. A resumed
run first drops the records past its restored step (written after the last checkpoint of a killed run),
so no step appears twice.
"""

from __future__ import annotations

import json
import logging
import os

logger = logging.getLogger(__name__)
METRICS_FILE = "metrics.jsonl"
LOSS_PLOT = "loss_curves.png"


class MetricsLog:
    """TensorBoard scalars and a JSON-lines file (process 0 only; `enabled=False` elsewhere)."""

    def __init__(self, workdir: str, enabled: bool, last_step: int = 0):
        """Records past `last_step` (left by a run killed after its last checkpoint) are dropped first."""
        self.enabled = enabled
        self.path = os.path.join(workdir, METRICS_FILE)
        self.writer = None
        if enabled:
            truncate_metrics(self.path, last_step)
            import tensorflow as tf

            self.writer = tf.summary.create_file_writer(os.path.join(workdir, "tensorboard"))

    def write(self, step: int, split: str, metrics: dict) -> None:
        if not self.enabled:
            return
        record = {"step": step, "split": split, **{k: float(v) for k, v in metrics.items()}}
        with open(self.path, "a") as handle:
            handle.write(json.dumps(record) + "\n")
        import tensorflow as tf

        with self.writer.as_default():
            for key, value in metrics.items():
                tf.summary.scalar(f"{split}/{key}", float(value), step=step)
        self.writer.flush()


def truncate_metrics(path: str, last_step: int) -> None:
    """Keeps the records of steps <= `last_step` in the JSON-lines file at `path` (atomically rewritten)."""
    if not os.path.exists(path):
        return
    with open(path) as handle:
        lines = [line for line in handle if line.strip()]
    kept = [line for line in lines if json.loads(line)["step"] <= last_step]
    if len(kept) == len(lines):
        return
    with open(path + ".tmp", "w") as handle:
        handle.writelines(kept)
    os.replace(path + ".tmp", path)
    logger.info("metrics.jsonl: dropped %d records past step %d (written after the last checkpoint)",
                len(lines) - len(kept), last_step)


def read_metrics(workdir: str) -> list[dict]:
    with open(os.path.join(workdir, METRICS_FILE)) as handle:
        return [json.loads(line) for line in handle]


def plot_metrics(workdir: str) -> str:
    """workdir/loss_curves.png: train and validation losses against steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = read_metrics(workdir)
    keys = [k for k in ("loss", "action_loss", "llm_loss") if any(k in r for r in records)]
    figure, axes = plt.subplots(1, len(keys), figsize=(4.5 * len(keys), 3.2), squeeze=False)
    for axis, key in zip(axes[0], keys):
        for split, style in (("train", "-"), ("val", "o-")):
            points = [(r["step"], r[key]) for r in records if r["split"] == split and key in r]
            if points:
                axis.plot(*zip(*points), style, label=split, markersize=3)
        axis.set(title=key, xlabel="step", yscale="log")
        axis.legend()
    figure.tight_layout()
    path = os.path.join(workdir, LOSS_PLOT)
    figure.savefig(path, dpi=100)
    plt.close(figure)
    return path
