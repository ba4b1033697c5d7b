"""Training checkpoints with orbax: async saves every N steps, keep K, save on preemption, exact resume.

A training checkpoint at step s holds the whole train state pytree (params,
optimizer state, RNG key, step) and a JSON `meta` record (the data iterator
position and anything else the loop needs to continue exactly). Beside the
step directories, `Checkpointer.write_json` keeps the run's config and
normalisation statistics, which evaluation reads.

Faults: a save that runs out of space (at once, or later in orbax's background thread, which surfaces
at the next save, wait or close) raises `DiskFullError` in one line naming the step, the space it needed
and the last committed checkpoint; earlier checkpoints are untouched (orbax commits a step by renaming
its finished temporary folder). A checkpoint that cannot be read raises `CheckpointDamagedError` naming
the step and the committed ones before it, which `set_aside_later_checkpoints` makes the latest again
(`--config.resume_from_step=N`).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import signal
import threading

import jax
import orbax.checkpoint as ocp
from etils import epath

from pointvla_jax.core.errors import DiskFullError, disk_full_cause, space_report
from pointvla_jax.policy.checkpoint import drop_closed_event_loop_reports

logger = logging.getLogger(__name__)


class Checkpointer:
    """An orbax CheckpointManager over `directory`/checkpoints, with JSON side files in `directory`."""

    def __init__(self, directory: str, save_every: int, max_to_keep: int = 3, async_save: bool = True):
        self.directory = os.path.abspath(directory)
        options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, save_interval_steps=save_every,
                                               enable_async_checkpointing=async_save, create=True,
                                               # a save that failed (a full disk) leaves its temporary
                                               # folder; the next run's manager removes it
                                               cleanup_tmp_directories=True)
        self.manager = ocp.CheckpointManager(os.path.join(self.directory, "checkpoints"), options=options)
        self._pending: tuple[int, int] | None = None  # (step, bytes) of the save started last
        self._failed = False  # a save failed: close() then only lets orbax's threads go
        drop_closed_event_loop_reports()  # a failed save's writes in flight would report the closed loop each

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def all_steps(self) -> list[int]:
        return list(self.manager.all_steps())

    def committed_steps(self) -> list[int]:
        """The steps whose checkpoint orbax committed, read from disk (not orbax's list, which counts a save
        that is still being written or that failed)."""
        return committed_steps(os.path.join(self.directory, "checkpoints"))

    def save(self, step: int, state, meta: dict, force: bool = False) -> bool:
        """Starts an (async) save if `step` is due, or always with `force`; returns whether it saved.

        Raises DiskFullError if this save, or the previous one still being written, ran out of space."""
        needed = _tree_bytes(state)
        with self._disk_full_said(step, needed):
            saved = self.manager.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                                                    meta=ocp.args.JsonSave(meta)), force=force)
        if saved:
            self._pending = (step, needed)
            logger.info("checkpoint: saving step %d to %s", step, self.manager.directory)
        return saved

    @contextlib.contextmanager
    def _disk_full_said(self, step: int | None = None, needed: int | None = None):
        """Turns a full disk inside orbax (of this save or of the pending async one) into one DiskFullError."""
        try:
            yield
        except Exception as error:
            cause = disk_full_cause(error)
            if cause is None:
                raise
            self._failed = True
            pending = self._pending if self._pending and self._pending[0] not in self.committed_steps() else None
            failed_step, needed = pending if pending else (step, needed)
            committed = self.committed_steps()
            last = (f"the last good checkpoint is step {committed[-1]} (earlier ones are intact)" if committed
                    else "no checkpoint was committed yet")
            where = f"the checkpoint of step {failed_step}" if failed_step is not None else "a checkpoint"
            raise DiskFullError(
                f"no space left on device while saving {where} to {self.manager.directory} "
                f"({space_report(str(self.manager.directory), needed)}; {cause}); {last}: free space (or lower "
                "--config.keep_checkpoints), then rerun the same command to resume") from None

    def restore(self, abstract_state, step: int | None = None):
        """(state, meta) of `step` (default: the latest); `abstract_state` gives structure, dtypes, shardings."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no checkpoint in {self.manager.directory}")
        try:
            self.check_structure(abstract_state, step)
            restored = self.manager.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract_state), meta=ocp.args.JsonRestore()))
        except CheckpointMismatchError:
            raise
        except Exception as error:  # a deleted or truncated file: TensorStore's long traceback, said in a line
            raise self._damaged(step, error) from error
        return restored["state"], restored["meta"]

    def _damaged(self, step: int, error: Exception) -> "CheckpointDamagedError":
        lines = [line.strip() for line in str(error).strip().splitlines() if line.strip()]
        reason = f"{type(error).__name__}: {lines[0][:300] if lines else ''}"
        earlier = [s for s in self.committed_steps() if s < step]
        if earlier:
            advice = (f"the earlier checkpoint{'s' if len(earlier) > 1 else ''} {', '.join(map(str, earlier))} "
                      f"{'are' if len(earlier) > 1 else 'is'} on disk: resume from step {earlier[-1]} with "
                      f"--config.resume_from_step={earlier[-1]} (the later ones are moved to "
                      f"{os.path.join(self.directory, SET_ASIDE_DIR)}), or start afresh in another workdir")
        else:
            advice = "no earlier checkpoint is on disk: start afresh in another workdir (--config.workdir=NEW_DIR)"
        return CheckpointDamagedError(f"the checkpoint of step {step} in {self.manager.directory} cannot be read "
                                      f"({reason}); {advice}")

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
        """Waits for the pending async save; DiskFullError if it ran out of space."""
        with self._disk_full_said():
            self.manager.wait_until_finished()

    def close(self) -> None:
        """Waits for the pending save and closes the manager. After a failed save (already raised) the
        manager's errors are not raised again: a second report, or orbax's own once its loop is closed,
        would bury the first."""
        if self._failed:
            with contextlib.suppress(Exception):
                self.manager.close()
            return
        with self._disk_full_said():
            self.manager.wait_until_finished()
        self.manager.close()


class CheckpointMismatchError(ValueError):
    """A checkpoint's parameter paths or shapes differ from what the resuming run builds."""


class CheckpointDamagedError(ValueError):
    """A checkpoint's files cannot be read (deleted, truncated, corrupted); the message names the earlier ones."""


# Where `set_aside_later_checkpoints` moves the checkpoints after the one a run resumes from (WORKDIR/...).
SET_ASIDE_DIR = "checkpoints_set_aside"
RESUMED_FROM_FILE = "resumed_from.json"


def committed_steps(checkpoints_dir: str) -> list[int]:
    """The step folders orbax committed under `checkpoints_dir` (named by the bare step; a save still being
    written, or one that failed, is a temporary folder of another name)."""
    if not os.path.isdir(checkpoints_dir):
        return []
    return sorted(int(name) for name in os.listdir(checkpoints_dir)
                  if name.isdigit() and os.path.isdir(os.path.join(checkpoints_dir, name)))


def set_aside_later_checkpoints(workdir: str, step: int) -> list[int]:
    """Makes checkpoint `step` the latest: moves every later one to WORKDIR/checkpoints_set_aside/STEP
    (kept, not deleted: a damaged one may still be inspected). Returns the steps moved.

    Done once per `step`: WORKDIR/checkpoints_set_aside/resumed_from.json records it, and a later run with the
    same `resume_from_step` (the same command rerun after a preemption) keeps the checkpoints saved since.

    Raises ValueError when `step` has no committed checkpoint (naming those there are).
    """
    aside = os.path.join(workdir, SET_ASIDE_DIR)
    record = os.path.join(aside, RESUMED_FROM_FILE)
    if os.path.isfile(record):
        with open(record) as handle:
            if json.load(handle).get("step") == step:
                logger.info("resume_from_step=%d was applied before (%s): the checkpoints since are kept", step,
                            record)
                return []
    checkpoints_dir = os.path.join(workdir, "checkpoints")
    steps = committed_steps(checkpoints_dir)
    if step not in steps:
        raise ValueError(f"config.resume_from_step={step}: no checkpoint of that step in {checkpoints_dir} "
                         f"(there are: {', '.join(map(str, steps)) or 'none'})")
    later = [s for s in steps if s > step]
    os.makedirs(aside, exist_ok=True)
    for moved in later:
        target = os.path.join(aside, str(moved))
        if os.path.exists(target):  # set aside before: the older copy goes, this one is kept
            shutil.rmtree(target)
        os.replace(os.path.join(checkpoints_dir, str(moved)), target)
    with open(record, "w") as handle:
        json.dump({"step": step, "set_aside": later}, handle)
    if later:
        logger.warning("resuming from step %d: moved the later checkpoints %s to %s", step,
                       ", ".join(map(str, later)), aside)
    return later


def _tree_bytes(tree) -> int:
    """The bytes of a pytree's array leaves (about a checkpoint's size on disk, before compression)."""
    return sum(int(getattr(leaf, "nbytes", 0)) for leaf in jax.tree_util.tree_leaves(tree))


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
        """Whether to save and stop after `step`. With several processes every one must agree (each then
        joins the collective save): a SIGTERM to any one process stops all of them at the same step, as does
        jax's preemption notice. Every process calls it once per step, so the collectives line up."""
        if jax.process_count() == 1:
            return self._flag.is_set()
        import numpy as np
        from jax.experimental import multihost_utils

        signalled = multihost_utils.process_allgather(np.asarray(self._flag.is_set(), np.int32))
        preempted = bool(multihost_utils.reached_preemption_sync_point(step))
        return bool(np.any(signalled)) or preempted
