"""Training checkpoints with orbax: async saves every N steps, keep K, save on preemption, exact resume.

A training checkpoint at step s holds the whole train state pytree (params,
optimizer state, RNG key, step) and a JSON `meta` record (the data iterator
position and anything else the loop needs to continue exactly). Beside the
step directories, `Checkpointer.write_json` keeps the run's config and
normalisation statistics, which evaluation reads.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import threading

import jax
import orbax.checkpoint as ocp
from etils import epath

logger = logging.getLogger(__name__)


class Checkpointer:
    """An orbax CheckpointManager over `directory`/checkpoints, with JSON side files in `directory`."""

    def __init__(self, directory: str, save_every: int, max_to_keep: int = 3, async_save: bool = True):
        self.directory = os.path.abspath(directory)
        options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, save_interval_steps=save_every,
                                               enable_async_checkpointing=async_save, create=True)
        self.manager = ocp.CheckpointManager(os.path.join(self.directory, "checkpoints"), options=options)

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def all_steps(self) -> list[int]:
        return list(self.manager.all_steps())

    def save(self, step: int, state, meta: dict, force: bool = False) -> bool:
        """Starts an (async) save if `step` is due, or always with `force`; returns whether it saved."""
        saved = self.manager.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                                                meta=ocp.args.JsonSave(meta)), force=force)
        if saved:
            logger.info("checkpoint: saving step %d to %s", step, self.manager.directory)
        return saved

    def restore(self, abstract_state, step: int | None = None):
        """(state, meta) of `step` (default: the latest); `abstract_state` gives structure, dtypes, shardings."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no checkpoint in {self.manager.directory}")
        self.check_structure(abstract_state, step)
        restored = self.manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract_state), meta=ocp.args.JsonRestore()))
        return restored["state"], restored["meta"]

    def check_structure(self, abstract_state, step: int) -> None:
        """Raises CheckpointMismatchError naming every parameter whose path or shape differs from `abstract_state`."""
        directory = os.path.join(str(self.manager.directory), str(step), "state")
        stored = _shapes(ocp.StandardCheckpointHandler().metadata(epath.Path(directory)).tree)
        expected = _shapes(abstract_state)
        problems = [f"  {path}: checkpoint {stored[path]}, this run {expected[path]}"
                    for path in sorted(set(stored) & set(expected)) if stored[path] != expected[path]]
        problems += [f"  {path}: only in the checkpoint" for path in sorted(set(stored) - set(expected))]
        problems += [f"  {path}: only in this run" for path in sorted(set(expected) - set(stored))]
        if problems:
            shown = "\n".join(problems[:20]) + (f"\n  ... and {len(problems) - 20} more" if len(problems) > 20 else "")
            raise CheckpointMismatchError(
                f"the checkpoint of step {step} in {self.manager.directory} does not fit the model of this config "
                f"({len(problems)} differences):\n{shown}\nIt was written by a run of another architecture or "
                "optimizer: resume with that run's config, or start this one in another workdir.")

    def write_json(self, name: str, value: dict) -> str:
        """Writes `directory/name` (e.g. config.json, dataset_statistics.json) from process 0 only."""
        path = os.path.join(self.directory, name)
        if jax.process_index() == 0:
            os.makedirs(self.directory, exist_ok=True)
            with open(path + ".tmp", "w") as handle:
                json.dump(value, handle, indent=2, default=str)
            os.replace(path + ".tmp", path)
        return path

    def wait(self) -> None:
        self.manager.wait_until_finished()

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()


class CheckpointMismatchError(ValueError):
    """A checkpoint's parameter paths or shapes differ from what the resuming run builds."""


def _key_name(key) -> str:
    for attribute in ("key", "name", "idx"):
        if hasattr(key, attribute):
            return str(getattr(key, attribute))
    return str(key)


def _shapes(tree) -> dict[str, tuple[int, ...]]:
    """{"params/blocks_0/attn/qkv/kernel": shape, ...}: NamedTuple fields and dict keys named alike."""
    return {"/".join(_key_name(k) for k in path): tuple(leaf.shape)
            for path, leaf in jax.tree_util.tree_leaves_with_path(tree)}


def abstract_like(tree):
    """ShapeDtypeStructs (with shardings where the leaves have them) describing `tree`, for restore."""
    return jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, tree)


class PreemptionGuard:
    """Turns SIGTERM (and multi-host preemption notices) into a flag the loop polls to save and stop."""

    def __init__(self):
        self._flag = threading.Event()
        self._previous = None

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGTERM, self._handle)
        return self

    def __exit__(self, *exc):
        if self._previous is not None:
            signal.signal(signal.SIGTERM, self._previous)

    def _handle(self, signum, frame):
        logger.warning("received signal %d: saving a checkpoint and stopping", signum)
        self._flag.set()

    @property
    def requested(self) -> bool:
        """Whether this process received the signal (no multi-host agreement asked)."""
        return self._flag.is_set()

    def should_stop(self, step: int) -> bool:
        if self._flag.is_set():
            return True
        if jax.process_count() > 1:
            from jax.experimental import multihost_utils

            return bool(multihost_utils.reached_preemption_sync_point(step))
        return False
