"""The training loop behind `train.py`: data → policy batches → sharded steps → logs, checkpoints, export.

Exact resume: the train state (params, optimizer state, base RNG, step) is
checkpointed with the number of batches consumed; the data pipeline is
deterministic for a seed, so a resumed run rebuilds it and skips that many
batches, and the step draws its noise from `fold_in(rng, step)` itself. An interrupted
and resumed run therefore computes the same losses as an uninterrupted one.
"""

from __future__ import annotations

import copy
import itertools
import json
import logging
import os
import time
from collections.abc import Iterable

import jax
import ml_collections
import numpy as np

from pointvla_jax.config import validate_config
from pointvla_jax.data import pipeline
from pointvla_jax.data.key_map import entry_keys
from pointvla_jax.data.text import as_text
from pointvla_jax.diffusion import dexvla_scheduler
from pointvla_jax.models.pointvla import PointVLA, pointvla_loss_terms
from pointvla_jax.training import distributed, sharding
from pointvla_jax.training.batches import flatten_images, policy_batch
from pointvla_jax.training.checkpoints import Checkpointer, PreemptionGuard
from pointvla_jax.training.export import export_policy
from pointvla_jax.training.initial_state import random_params, training_setup
from pointvla_jax.training.input_feed import InputFeed
from pointvla_jax.training.optimizer import learning_rate_schedule, log_parameter_counts
from pointvla_jax.training.parallel import Placement, make_placement
from pointvla_jax.training.policy_setup import ensure_processor_dir, initial_policy, make_processor, policy_config
from pointvla_jax.training.train_step import pooled_metrics
from pointvla_jax.training.workdir import check_stored_statistics, prepare_workdir

logger = logging.getLogger(__name__)
METRICS_FILE = "metrics.jsonl"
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
    logging.getLogger("pointvla_jax").setLevel(logging.INFO)


class _QuietSaveWaits(logging.Filter):
    """Drops orbax's warning that a save waited over 1 s for the previous one to finish.

    With a small `checkpoint_every` and the input off the training thread, steps come faster than a
    busy host writes checkpoints, and orbax warns at every save; the wait itself is expected (a save
    never overlaps the previous one), and the console stays the progress bar and this project's lines.
    """

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("Waiting for previous save to complete")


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


class MetricsLog:
    """Console lines, TensorBoard scalars and a JSON-lines file (process 0 only)."""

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
    path = os.path.join(workdir, "loss_curves.png")
    figure.savefig(path, dpi=100)
    plt.close(figure)
    return path


def _progress(total: int, initial: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, disable=not enabled, unit="step", dynamic_ncols=True)


def train(config: ml_collections.ConfigDict) -> dict:
    """Runs (or resumes, or extends) the training the config describes.

    Returns:
      {"step": last step, "workdir": ..., "export": path or None, "status": "finished" (num_steps
      reached), "preempted" (SIGTERM: checkpoint saved, exit with PREEMPTED_EXIT_CODE) or
      "stopped" (stop_after_steps reached, checkpoint saved)}.
    Raises:
      WorkdirMismatchError: the workdir's run has another model, data or optimizer config.
      NonFiniteLossError: a step's loss or gradient norm is NaN or infinite (nothing after the
        last finite step is saved).
    """
    sharding.initialize_distributed()
    validate_config(config, "train", num_devices=jax.device_count(), process_count=jax.process_count())
    workdir = os.path.abspath(config.workdir)
    is_main = jax.process_index() == 0
    with PreemptionGuard() as guard:
        resumes = prepare_workdir(workdir, config, write=is_main)
        check_stored_statistics(workdir, config, resumes, write=is_main)
        return _train(config, workdir, is_main, guard)


def _train(config: ml_collections.ConfigDict, workdir: str, is_main: bool, guard: PreemptionGuard) -> dict:
    data_config = config.data
    statistics = pipeline.load_or_compute_statistics(data_config, workdir)
    # Reading every instruction costs a pass over the datasets: only for a tokenizer still to train.
    trains_tokenizer = not config.processor.path and not os.path.isfile(
        os.path.join(workdir, "processor", "tokenizer_config.json"))
    processor_dir = ensure_processor_dir(config, workdir, dataset_texts(data_config) if trains_tokenizer else ())
    distributed.wait_for_all_processes("processor_ready")  # process 0 trained the tiny tokenizer alone
    processor = make_processor(config, processor_dir)
    model, make_params, host_params = _initial_params(config, processor)
    expert = model.config.expert
    pipeline.check_statistics_dimensions(statistics, expert.state_dim, expert.action_dim)
    setup = training_setup(config, model, make_params, *host_params)
    counts = log_parameter_counts(setup.abstract_params, setup.labels, logger)
    scheduler = dexvla_scheduler(model.config.expert.prediction_type)
    loss_fn = lambda p, batch, keys: pointvla_loss_terms(model, p, flatten_images(batch), keys, scheduler)

    parallel = config.parallel
    mesh = sharding.make_mesh(fsdp=parallel.fsdp)
    local_batch = sharding.check_global_batch(config.batch_size, mesh)
    placement = make_placement(parallel.mode, mesh, setup.abstract_state)
    step_fn = placement.train_step(loss_fn, setup.optimizer, setup.labels, setup.schedule, parallel.grad_accum_steps)
    eval_fn = placement.eval_step(loss_fn)

    checkpointer = Checkpointer(workdir, save_every=config.checkpoint_every, max_to_keep=config.keep_checkpoints)
    start_step, consumed = 0, 0
    distributed.wait_for_all_processes("state_ready")  # the first cross-process transfer follows
    if checkpointer.latest_step() is not None:
        # Straight into the state's shardings; nothing is initialised first.
        restored, meta = checkpointer.restore(placement.abstract_state(setup.abstract_state))
        state = placement.put_state(restored)
        start_step, consumed = int(meta["step"]), int(meta["batches_consumed"])
        logger.info("resumed from step %d (%d batches consumed)", start_step, consumed)
        _log_schedule_change(config, meta, start_step)
    else:
        state = placement.create_state(setup.init_state, *setup.init_args)
    del host_params, setup  # an init_checkpoint's host copy is on the devices now

    use_points = bool(expert.inject_blocks)
    train_batches = pipeline.numpy_batches(
        pipeline.make_dataset(data_config, "train", statistics).skip(consumed))
    log = MetricsLog(workdir, is_main, last_step=start_step)
    if is_main:
        logger.info("training %s params (%s frozen) for %d steps, batch %d on %d devices (%s, fsdp=%d)",
                    f"{counts['trainable']:,}", f"{counts['frozen']:,}", config.num_steps, config.batch_size,
                    mesh.size, parallel.mode, parallel.fsdp)

    def prepare(raw: dict, processor=processor) -> dict:
        # The diffusion noise is drawn inside the step (train_step.row_keys): the batch is data alone.
        batch = policy_batch(raw, processor, train=True, use_points=use_points, use_reasoning=config.use_reasoning)
        return placement.put_batch(batch)

    def validate(step: int) -> None:
        if not config.eval_every or data_config.val_fraction == 0:
            return
        raw = pipeline.numpy_batches(pipeline.make_dataset(data_config, "val", statistics))
        # An incomplete last batch would not split over the devices.
        full = itertools.takewhile(lambda batch: len(batch["state"]) == local_batch, raw)
        with InputFeed(itertools.islice(full, config.val_batches), make_train_batch,
                       workers=data_config.processor_workers, ahead=data_config.device_prefetch,
                       name="val_input") as val_feed:
            metrics = validation_metrics(eval_fn, state.params, val_feed, placement, config.seed + 1)
        if metrics:
            log.write(step, "val", metrics)
            logger.info("step %d val %s", step, " ".join(f"{k}={v:.4f}" for k, v in metrics.items()))

    def check_finite(step: int, metrics: dict) -> None:
        """Stops the run at the first non-finite step, before its state can be checkpointed."""
        values = placement.fetch({k: metrics[k] for k in ("loss", "grad_norm")})
        bad = {k: values[k] for k in ("loss", "grad_norm") if not np.isfinite(values[k])}
        if bad:
            checkpointer.wait()
            last = checkpointer.latest_step()
            saved = f"the last good checkpoint is step {last} in {workdir}" if last is not None else "no checkpoint"
            raise NonFiniteLossError(
                f"step {step}: {', '.join(f'{k}={v}' for k, v in bad.items())}: training diverged and was stopped; "
                f"nothing from step {step} on was saved ({saved}). The same config diverges again on resume: "
                "lower optimizer.learning_rate, set optimizer.clip_grad_norm, or look for NaN/inf in the data.")

    def make_train_batch():
        """One input worker's transform, with its own processor (a tokenizer is not documented thread-safe)."""
        own = copy.deepcopy(processor) if data_config.processor_workers else processor
        return lambda raw, index: prepare(raw, own)

    # Batch i is prepare(raw batch i, step i) as in a serial loop; the workers only make it earlier, and
    # make none past the last step this process trains (work that would compete with the final saves).
    last_step_here = config.num_steps
    if config.stop_after_steps:
        last_step_here = min(last_step_here, start_step + config.stop_after_steps)
    feed = InputFeed(itertools.islice(train_batches, max(last_step_here - start_step, 0)), make_train_batch,
                     first_index=start_step, workers=data_config.processor_workers,
                     ahead=data_config.device_prefetch, name="train_input")
    step, status = start_step, "finished"
    last_time, last_step, last_wait = time.perf_counter(), step, 0.0
    unchecked = None  # (step, metrics) of the step whose loss is checked once the next step is queued
    with _progress(config.num_steps, start_step, is_main) as progress:
        try:
            preempted = guard.requested  # a SIGTERM during setup: nothing new to save
            while step < config.num_steps and not preempted:
                batch = next(feed)
                state, metrics = step_fn(state, batch)
                step, consumed = step + 1, consumed + 1
                if unchecked is not None:
                    check_finite(*unchecked)
                unchecked = (step, metrics)
                progress.update(1)
                if step % config.log_every == 0 or step == config.num_steps:
                    now = time.perf_counter()
                    elapsed = max(now - last_time, 1e-9)
                    rate = (step - last_step) * config.batch_size / elapsed
                    # The share of the interval the training thread stood waiting for its next batch.
                    wait_fraction = min((feed.wait_seconds - last_wait) / elapsed, 1.0)
                    last_time, last_step, last_wait = now, step, feed.wait_seconds
                    record = {**placement.fetch(metrics), "samples_per_second": rate,
                              "input_wait_fraction": wait_fraction}
                    log.write(step, "train", record)
                    progress.set_postfix(loss=f"{record['loss']:.4f}", samples_s=f"{rate:.1f}",
                                         input_wait=f"{wait_fraction:.0%}")
                if config.eval_every and step % config.eval_every == 0:
                    validate(step)
                preempted = guard.should_stop(step)
                stopped = bool(config.stop_after_steps) and step - start_step >= config.stop_after_steps
                if preempted or stopped or step == config.num_steps or step % config.checkpoint_every == 0:
                    check_finite(*unchecked)
                    unchecked = None
                    checkpointer.save(step, placement.first_replica(state),
                                      {"step": step, "batches_consumed": consumed, "num_steps": config.num_steps,
                                       "warmup_steps": config.optimizer.warmup_steps},
                                      force=True)
                    if config.export.every and step % config.export.every == 0 and is_main:
                        # Kept beside the checkpoints (which rotate) so a learning curve can be evaluated later.
                        export_policy(os.path.join(workdir, "exports", f"step_{step}"), model,
                                      placement.first_replica(state).params, statistics, processor_dir,
                                      dtype=config.export.dtype, config=config, overwrite=True, step=step)
                if preempted or stopped:
                    break
            if preempted:
                status = "preempted"
            elif step < config.num_steps:
                status = "stopped"
        finally:
            feed.close()  # before the checkpointer: no worker is left transferring a batch
            checkpointer.close()
    export_dir = None
    if status == "finished" and config.export.enabled and is_main:
        # A re-run or extended run replaces its own export (atomically, in pointvla_jax.policy.export).
        export_dir = export_policy(os.path.join(workdir, "export"), model, placement.first_replica(state).params,
                                   statistics, processor_dir, dtype=config.export.dtype, config=config,
                                   overwrite=True, step=step)
    if is_main and os.path.exists(log.path):
        plot_metrics(workdir)
    if status == "finished":
        logger.info("done at step %d; workdir %s; export %s", step, workdir, export_dir or "(disabled)")
    else:
        saved = "its checkpoint is saved" if step > start_step else "nothing new to save"
        logger.warning("stopped at step %d of %d (%s); %s: rerun the same command to resume", step,
                       config.num_steps, "SIGTERM" if status == "preempted" else "stop_after_steps", saved)
    return {"step": step, "workdir": workdir, "export": export_dir, "status": status}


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
