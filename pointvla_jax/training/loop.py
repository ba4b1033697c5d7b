"""The training loop behind `train.py`: data → policy batches → sharded steps → logs, checkpoints, export.

Exact resume: the train state (params, optimizer state, base RNG, step) is
checkpointed with the number of batches consumed; the data pipeline is
deterministic for a seed, so a resumed run rebuilds it and skips that many
batches, and the step draws its noise from `fold_in(rng, step)` itself. An interrupted
and resumed run therefore computes the same losses as an uninterrupted one.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import itertools
import logging
import os
import time
from collections.abc import Callable, Iterable
from typing import Any

import jax
import ml_collections
import numpy as np

from pointvla_jax.core.errors import DiskFullError, disk_full_cause
from pointvla_jax.core.run_lock import DirectoryLock
from pointvla_jax.data import pipeline
from pointvla_jax.data.key_map import entry_keys
from pointvla_jax.data.processor import VLAProcessor
from pointvla_jax.data.text import as_text
from pointvla_jax.models.pointvla import PointVLA, pointvla_loss_terms
from pointvla_jax.models.sampling import expert_scheduler
from pointvla_jax.policy.batches import flatten_images, policy_batch
from pointvla_jax.training import distributed, sharding
from pointvla_jax.training.checkpoints import Checkpointer, PreemptionGuard, set_aside_later_checkpoints
from pointvla_jax.training.config import check_device_split
from pointvla_jax.training.export import export_policy
from pointvla_jax.training.initial_state import TrainingSetup, random_params, training_setup
from pointvla_jax.training.input_feed import InputFeed
from pointvla_jax.training.metrics_log import MetricsLog, plot_metrics
from pointvla_jax.training.optimizer import learning_rate_schedule, log_parameter_counts
from pointvla_jax.training.parallel import Placement, make_placement
from pointvla_jax.training.policy_setup import ensure_processor_dir, initial_policy, make_processor, policy_config
from pointvla_jax.training.train_step import pooled_metrics
from pointvla_jax.training.workdir import (
    check_dataset_fingerprints,
    check_stored_statistics,
    check_writable,
    prepare_workdir,
    record_config,
)

logger = logging.getLogger(__name__)
# A run stopped by SIGTERM (checkpoint saved, not finished) exits with 128 + 15, as a shell reports a
# process ended by that signal: schedulers requeue it, and the rerun resumes.
PREEMPTED_EXIT_CODE = 143
# Libraries that log every file they touch at INFO; the console keeps them at WARNING unless verbose.
CHATTY_LOGGERS = ("absl", "orbax", "tensorflow", "tensorflow_datasets", "jax")


class NonFiniteLossError(FloatingPointError):
    """A train step produced a NaN or infinite loss or gradient; the run stops before saving it."""


def configure_logging(verbose: bool = False) -> None:
    """The console: this project's INFO lines and the progress bar; libraries at WARNING unless `verbose`.

    Call it after absl has set up logging (inside `app.run`'s main).
    """
    from absl import logging as absl_logging

    absl_logging.set_verbosity(absl_logging.INFO if verbose else absl_logging.WARNING)
    for name in CHATTY_LOGGERS:
        logging.getLogger(name).setLevel(logging.INFO if verbose else logging.WARNING)
    if not verbose and not any(isinstance(f, _QuietSaveWaits) for f in logging.getLogger("absl").filters):
        logging.getLogger("absl").addFilter(_QuietSaveWaits())
        logging.getLogger("absl").addFilter(_QuietDiskFull())
    logging.getLogger("pointvla_jax").setLevel(logging.INFO)


class _QuietSaveWaits(logging.Filter):
    """Drops orbax's warning that a save waited over 1 s for the previous one to finish.

    With a small `checkpoint_every` and the input off the training thread, steps come faster than a
    busy host writes checkpoints, and orbax warns at every save; the wait itself is expected (a save
    never overlaps the previous one), and the console stays the progress bar and this project's lines.
    """

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("Waiting for previous save to complete")


class _QuietDiskFull(logging.Filter):
    """Drops orbax's error records (each a traceback of ~100 lines, from every thread of the failed save)
    about a full disk: the save's error is then raised as one `DiskFullError` line saying the same."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno < logging.ERROR:
            return True
        error = record.exc_info[1] if record.exc_info else None
        return disk_full_cause(error) is None and disk_full_cause(RuntimeError(record.getMessage())) is None


def dataset_texts(data_config: ml_collections.ConfigDict) -> list[str]:
    """Every distinct instruction and reasoning of the datasets (to train a tiny tokenizer on)."""
    import tensorflow_datasets as tfds

    texts = set()
    for name, entry in data_config.datasets.items():
        builder, dataset_keys = entry_keys(entry, name)  # a key-mapped dataset's language key
        keys = [k for k in (dataset_keys.language, dataset_keys.reasoning) if k]
        # Steps undecoded, as the pipeline reads them: a text is its stored string, and the images and point
        # clouds are not decoded only to be dropped.
        episodes = builder.as_dataset(split="train", decoders={"steps": tfds.decode.SkipDecoding()})
        for episode in episodes.map(lambda e, keys=keys: {k: e["steps"][k] for k in keys}).as_numpy_iterator():
            texts.update(as_text(text) for k in keys for text in episode[k])
    return sorted(t for t in texts if t)


def _progress(total: int, initial: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, disable=not enabled, unit="step", dynamic_ncols=True)


def train(config: ml_collections.ConfigDict, lock: DirectoryLock | None = None) -> dict:
    """Runs (or resumes, or extends) the training the config describes.

    The config is one `pointvla_jax.cli.config.validate_config` passed (train.py checks it before any work);
    only the split of the batch over the devices and hosts, which jax.distributed must know first, is
    checked here. Process 0 holds the workdir's lock (`core.run_lock`) for the whole run: `lock`, when the
    caller took it already (train.py does, before writing the quick start's dataset), else its own.

    Returns:
      {"step": last step, "workdir": ..., "export": path or None, "status": "finished" (num_steps
      reached), "preempted" (SIGTERM: checkpoint saved, exit with PREEMPTED_EXIT_CODE) or
      "stopped" (stop_after_steps reached, checkpoint saved)}.
    Raises:
      DirectoryBusyError: another run holds the workdir (nothing was read or written).
      WorkdirMismatchError: the workdir's run has another model, data or optimizer config.
      NonFiniteLossError: a step's loss or gradient norm is NaN or infinite (nothing after the
        last finite step is saved).
      DiskFullError: a checkpoint or the export ran out of space (one line; earlier checkpoints and the
        previous export are intact).
      CheckpointDamagedError: the checkpoint resumed from cannot be read (the earlier ones are named;
        `resume_from_step` picks one).
    """
    distributed.initialize_from_environment()  # a no-op when train.py started it or the job is one process
    check_device_split(config, jax.device_count(), jax.process_count())
    workdir = os.path.abspath(config.workdir)
    is_main = jax.process_index() == 0
    with contextlib.ExitStack() as held:
        if is_main and not (lock and lock.held):  # one run per workdir, before anything in it is read
            check_writable(workdir)
            held.enter_context(DirectoryLock.for_workdir(workdir, "train.py"))
        return _train_in_workdir(config, workdir, is_main)


def _train_in_workdir(config: ml_collections.ConfigDict, workdir: str, is_main: bool) -> dict:
    """`train`'s run, with the workdir's lock held."""
    with PreemptionGuard() as guard:
        if config.get("resume_from_step", 0) and is_main:  # before orbax lists the steps: N is the latest
            set_aside_later_checkpoints(workdir, config.resume_from_step)
        distributed.wait_for_all_processes("resume_step_chosen")
        resumes = prepare_workdir(workdir, config, write=is_main)
        check_stored_statistics(workdir, config, resumes, write=is_main)
        check_dataset_fingerprints(workdir, config, resumes, write=is_main)
        run, setup = _prepare_run(config, workdir, is_main)
        state, start_step, consumed = _initial_state(run, setup)
        del setup  # an init_checkpoint's host copy is on the devices now
        if is_main:  # every check passed (the datasets, the checkpoint restored): this run is the workdir's now
            record_config(workdir, config)
        log = MetricsLog(workdir, is_main, last_step=start_step)
        if is_main:
            counts, parallel = run.parameter_counts, config.parallel
            logger.info("training %s params (%s frozen) for %d steps, batch %d on %d devices (%s, fsdp=%d)",
                        f"{counts['trainable']:,}", f"{counts['frozen']:,}", config.num_steps, config.batch_size,
                        jax.device_count(), parallel.mode, parallel.fsdp)
        state, step, status = _run_steps(run, state, start_step, consumed, guard, log)
        return _finish(run, state, start_step, step, status, log)


@dataclasses.dataclass
class _Run:
    """What one training run holds from its setup to its export (`_prepare_run` builds it)."""

    config: ml_collections.ConfigDict
    workdir: str
    is_main: bool
    statistics: dict  # the normalisation statistics of the datasets
    processor_dir: str
    processor: VLAProcessor
    model: PointVLA
    placement: Placement
    step_fn: Callable  # (state, batch) → (state, metrics)
    eval_fn: Callable  # (params, batch, key) → loss terms
    local_batch: int  # rows this process feeds per step
    checkpointer: Checkpointer
    parameter_counts: dict  # trainable / frozen / total

    @property
    def uses_points(self) -> bool:
        return bool(self.model.config.expert.inject_blocks)


def _prepare_run(config: ml_collections.ConfigDict, workdir: str, is_main: bool) -> tuple[_Run, TrainingSetup]:
    """The statistics, processor, model, compiled steps and checkpointer of the run; its abstract train state."""
    statistics = pipeline.load_or_compute_statistics(config.data, workdir)
    # Reading every instruction costs a pass over the datasets: only for a tokenizer still to train.
    trains_tokenizer = not config.processor.path and not os.path.isfile(
        os.path.join(workdir, "processor", "tokenizer_config.json"))
    processor_dir = ensure_processor_dir(config, workdir, dataset_texts(config.data) if trains_tokenizer else ())
    distributed.wait_for_all_processes("processor_ready")  # process 0 trained the tiny tokenizer alone
    processor = make_processor(config, processor_dir)
    model, make_params, host_params = _initial_params(config, processor)
    expert = model.config.expert
    pipeline.check_statistics_dimensions(statistics, expert.state_dim, expert.action_dim)
    setup = training_setup(config, model, make_params, *host_params)
    counts = log_parameter_counts(setup.abstract_params, setup.labels, logger)
    scheduler = expert_scheduler(expert)
    loss_fn = lambda p, batch, keys: pointvla_loss_terms(model, p, flatten_images(batch), keys, scheduler)

    parallel = config.parallel
    mesh = sharding.make_mesh(fsdp=parallel.fsdp)
    placement = make_placement(parallel.mode, mesh, setup.abstract_state)
    run = _Run(config=config, workdir=workdir, is_main=is_main, statistics=statistics, processor_dir=processor_dir,
               processor=processor, model=model, placement=placement,
               step_fn=placement.train_step(loss_fn, setup.optimizer, setup.labels, setup.schedule,
                                            parallel.grad_accum_steps),
               eval_fn=placement.eval_step(loss_fn),
               local_batch=sharding.check_global_batch(config.batch_size, mesh),
               checkpointer=Checkpointer(workdir, save_every=config.checkpoint_every,
                                         max_to_keep=config.keep_checkpoints),
               parameter_counts=counts)
    if parallel.mode == "jit" and jax.devices()[0].platform != "cpu":
        from pointvla_jax.training.dry_run import check_memory_plan

        # Refuses up front a plan that cannot fit config.device_memory_gib, else the device's own limit.
        check_memory_plan(config, run.step_fn, placement, setup)
    return run, setup


def _initial_state(run: _Run, setup: TrainingSetup) -> tuple[Any, int, int]:
    """(state on the devices, its step, batches consumed): the latest checkpoint's, or a fresh one."""
    distributed.wait_for_all_processes("state_ready")  # the first cross-process transfer follows
    if run.checkpointer.latest_step() is None:
        return run.placement.create_state(setup.init_state, *setup.init_args), 0, 0
    # Straight into the state's shardings; nothing is initialised first.
    restored, meta = run.checkpointer.restore(run.placement.abstract_state(setup.abstract_state))
    start_step, consumed = int(meta["step"]), int(meta["batches_consumed"])
    logger.info("resumed from step %d (%d batches consumed)", start_step, consumed)
    _log_schedule_change(run.config, meta, start_step)
    return run.placement.put_state(restored), start_step, consumed


def _batch_transforms(run: _Run) -> Callable[[], Callable[[dict, int], dict]]:
    """The input feed's `make_transform`: each worker its own processor (a tokenizer is not documented
    thread-safe) turning raw pipeline batches into placed policy batches. The diffusion noise is drawn
    inside the step (train_step.row_keys): a batch is data alone."""
    config = run.config

    def make_transform():
        processor = copy.deepcopy(run.processor) if config.data.processor_workers else run.processor
        return lambda raw, index: run.placement.put_batch(policy_batch(
            raw, processor, train=True, use_points=run.uses_points, use_reasoning=config.use_reasoning))

    return make_transform


def _validate(run: _Run, state, step: int, log: MetricsLog) -> None:
    """One validation pass over `val_batches` full batches of the val split, logged at `step`."""
    config, data_config = run.config, run.config.data
    if not config.eval_every or data_config.val_fraction == 0:
        return
    raw = pipeline.numpy_batches(pipeline.make_dataset(data_config, "val", run.statistics))
    # An incomplete last batch would not split over the devices.
    full = itertools.takewhile(lambda batch: len(batch["state"]) == run.local_batch, raw)
    with InputFeed(itertools.islice(full, config.val_batches), _batch_transforms(run),
                   workers=data_config.processor_workers, ahead=data_config.device_prefetch,
                   name="val_input") as val_feed:
        metrics = validation_metrics(run.eval_fn, state.params, val_feed, run.placement, config.seed + 1)
    if metrics:
        log.write(step, "val", metrics)
        logger.info("step %d val %s", step, " ".join(f"{k}={v:.4f}" for k, v in metrics.items()))


def _check_finite(run: _Run, step: int, metrics: dict) -> None:
    """Stops the run at the first non-finite step, before its state can be checkpointed."""
    values = run.placement.fetch({k: metrics[k] for k in ("loss", "grad_norm")})
    bad = {k: values[k] for k in ("loss", "grad_norm") if not np.isfinite(values[k])}
    if bad:
        run.checkpointer.wait()
        last = run.checkpointer.latest_step()
        saved = f"the last good checkpoint is step {last} in {run.workdir}" if last is not None else "no checkpoint"
        raise NonFiniteLossError(
            f"step {step}: {', '.join(f'{k}={v}' for k, v in bad.items())}: training diverged and was stopped; "
            f"nothing from step {step} on was saved ({saved}). The same config diverges again on resume: "
            "lower optimizer.learning_rate, set optimizer.clip_grad_norm, or look for NaN/inf in the data.")


def _save(run: _Run, state, step: int, consumed: int) -> None:
    """A checkpoint of `step`, and its export under WORKDIR/exports when `export.every` says so."""
    config = run.config
    run.checkpointer.save(step, run.placement.first_replica(state),
                          {"step": step, "batches_consumed": consumed, "num_steps": config.num_steps,
                           "warmup_steps": config.optimizer.warmup_steps}, force=True)
    if config.export.every and step % config.export.every == 0:
        # Kept beside the checkpoints (which rotate) so a learning curve can be evaluated later.
        _export(run, state, os.path.join(run.workdir, "exports", f"step_{step}"), step)


def _export(run: _Run, state, directory: str, step: int) -> str | None:
    """Every process calls it; process 0 writes the export (the directory; None elsewhere).

    With several processes the params are gathered to every host first (a collective: each process holds
    only its shards), process 0 writes them alone (an orbax save of host arrays, `policy.checkpoint`), and
    the others wait at a barrier so that none exits, or trains on, before the export is complete.
    """
    params = run.placement.first_replica(state).params
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        params = multihost_utils.process_allgather(params, tiled=True)
    written = None
    if run.is_main:
        try:
            written = export_policy(directory, run.model, params, run.statistics, run.processor_dir,
                                    dtype=run.config.export.dtype, config=run.config, overwrite=True, step=step)
        except DiskFullError as error:
            committed = run.checkpointer.committed_steps()
            last = (f"the last good checkpoint is step {committed[-1]}: free space, then rerun the same command "
                    "(it resumes there and exports)" if committed else "no checkpoint was committed")
            raise DiskFullError(f"{error}; {last}") from None
    distributed.wait_for_all_processes(f"export_{step}_{os.path.basename(directory)}")
    return written


def _run_steps(run: _Run, state, start_step: int, consumed: int, guard: PreemptionGuard,
               log: MetricsLog) -> tuple[Any, int, str]:
    """Trains from `start_step` until num_steps, a SIGTERM or stop_after_steps; returns (state, step, status)."""
    config = run.config
    # Batch i is the transform of raw batch i, at step i, as in a serial loop; the workers only make it earlier,
    # and make none past the last step this process trains (work that would compete with the final saves).
    last_step_here = config.num_steps
    if config.stop_after_steps:
        last_step_here = min(last_step_here, start_step + config.stop_after_steps)
    train_batches = pipeline.numpy_batches(
        pipeline.make_dataset(config.data, "train", run.statistics).skip(consumed))
    feed = InputFeed(itertools.islice(train_batches, max(last_step_here - start_step, 0)), _batch_transforms(run),
                     first_index=start_step, workers=config.data.processor_workers,
                     ahead=config.data.device_prefetch, name="train_input")
    step, status = start_step, "finished"
    rate = _RateMeter(step, config.batch_size)
    unchecked = None  # (step, metrics) of the step whose loss is checked once the next step is queued
    with _progress(config.num_steps, start_step, run.is_main) as progress:
        try:
            preempted = guard.should_stop(start_step)  # a SIGTERM during setup (to any process): nothing new to save
            while step < config.num_steps and not preempted:
                state, metrics = run.step_fn(state, next(feed))
                step, consumed = step + 1, consumed + 1
                if unchecked is not None:
                    _check_finite(run, *unchecked)
                unchecked = (step, metrics)
                progress.update(1)
                if step % config.log_every == 0 or step == config.num_steps:
                    record = {**run.placement.fetch(metrics), **rate.since_last(step, feed.wait_seconds)}
                    log.write(step, "train", record)
                    progress.set_postfix(loss=f"{record['loss']:.4f}", samples_s=f"{record['samples_per_second']:.1f}",
                                         input_wait=f"{record['input_wait_fraction']:.0%}")
                if config.eval_every and step % config.eval_every == 0:
                    _validate(run, state, step, log)
                preempted = guard.should_stop(step)
                stopped = bool(config.stop_after_steps) and step - start_step >= config.stop_after_steps
                if preempted or stopped or step == config.num_steps or step % config.checkpoint_every == 0:
                    _check_finite(run, *unchecked)
                    unchecked = None
                    _save(run, state, step, consumed)
                if preempted or stopped:
                    break
            if preempted:
                status = "preempted"
            elif step < config.num_steps:
                status = "stopped"
        finally:
            feed.close()  # before the checkpointer: no worker is left transferring a batch
            run.checkpointer.close()
    return state, step, status


class _RateMeter:
    """Samples per second and the share of wall time the training thread waited for input, per log interval."""

    def __init__(self, step: int, batch_size: int):
        self.batch_size = batch_size
        self.last_time, self.last_step, self.last_wait = time.perf_counter(), step, 0.0

    def since_last(self, step: int, wait_seconds: float) -> dict[str, float]:
        now = time.perf_counter()
        elapsed = max(now - self.last_time, 1e-9)
        rates = {"samples_per_second": (step - self.last_step) * self.batch_size / elapsed,
                 "input_wait_fraction": min((wait_seconds - self.last_wait) / elapsed, 1.0)}
        self.last_time, self.last_step, self.last_wait = now, step, wait_seconds
        return rates


def _finish(run: _Run, state, start_step: int, step: int, status: str, log: MetricsLog) -> dict:
    """The export of a finished run (process 0), the loss plot and the closing log line."""
    config = run.config
    export_dir = None
    if status == "finished" and config.export.enabled:  # every process joins; process 0 writes
        # A re-run or extended run replaces its own export (atomically, in pointvla_jax.policy.export).
        export_dir = _export(run, state, os.path.join(run.workdir, "export"), step)
    if run.is_main and os.path.exists(log.path):
        try:
            plot_metrics(run.workdir)
        except OSError as error:  # the run itself is complete: a full disk costs only the picture
            if disk_full_cause(error) is None:
                raise
            logger.warning("could not write the loss plot into %s (%s); the checkpoints%s are complete",
                           run.workdir, disk_full_cause(error), " and the export" if export_dir else "")
    if status == "finished":
        written = export_dir or ("(written by process 0)" if config.export.enabled else "(disabled)")
        logger.info("done at step %d; workdir %s; export %s", step, run.workdir, written)
    else:
        saved = "its checkpoint is saved" if step > start_step else "nothing new to save"
        logger.warning("stopped at step %d of %d (%s); %s: rerun the same command to resume", step,
                       config.num_steps, "SIGTERM" if status == "preempted" else "stop_after_steps", saved)
    return {"step": step, "workdir": run.workdir, "export": export_dir, "status": status}


def validation_metrics(eval_fn, params, batches: Iterable[dict], placement: Placement, seed: int) -> dict[str, float]:
    """The validation losses of `params` over `batches` (device batches, in order): one mean over all of them.

    `eval_fn` is `placement.eval_step(loss_fn)`; batch i draws its noise from `fold_in(PRNGKey(seed), i)`,
    the same at every evaluation. Each term's sums and counts are added over the batches before the
    division (`train_step.pooled_metrics`), so a batch with more labelled tokens weighs more, as in one
    step over the whole validation set. {} when `batches` is empty.
    """
    val_key = jax.random.PRNGKey(seed)
    queued = []  # every batch dispatched before the first fetch: the device runs while the next batch is made
    for index, batch in enumerate(batches):
        batch_key = np.asarray(jax.random.fold_in(val_key, index))  # host: placed as the step wants it
        queued.append(eval_fn(params, batch, batch_key))
    return pooled_metrics(jax.device_get(placement.first_replica(terms)) for terms in queued)


def _initial_params(config: ml_collections.ConfigDict, processor) -> tuple:
    """(model, make_params, host params): a random init traced in the state's shardings, or `init_checkpoint`'s
    params read to host memory (with a fresh injector where it has none) and split over the devices from there."""
    if config.init_checkpoint:
        model, params = initial_policy(config, processor, jax.random.PRNGKey(config.seed))
        return model, lambda loaded: loaded, (params,)
    policy_cfg = policy_config(config, processor)
    return PointVLA(policy_cfg), random_params(policy_cfg, jax.random.PRNGKey(config.seed)), ()


def _log_schedule_change(config: ml_collections.ConfigDict, meta: dict, start_step: int) -> None:
    """Says how the learning-rate schedule of a run resumed with another num_steps changes."""
    recorded = int(meta.get("num_steps", config.num_steps))
    if recorded != config.num_steps and start_step < config.num_steps:
        opt = config.optimizer
        warmup = int(meta.get("warmup_steps", opt.warmup_steps))
        before = learning_rate_schedule(opt.learning_rate, recorded, warmup, opt.decay)(start_step)
        after = learning_rate_schedule(opt.learning_rate, config.num_steps, opt.warmup_steps, opt.decay)(start_step)
        logger.warning("num_steps %d → %d: the learning-rate schedule (%s decay) now spans %d steps; at step %d "
                       "the learning rate is %.3g (it was %.3g in the %d-step schedule)", recorded, config.num_steps,
                       opt.decay, config.num_steps, start_step, float(after), float(before), recorded)
