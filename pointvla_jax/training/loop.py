"""The training loop behind `train.py`: data → policy batches → sharded steps → logs, checkpoints, export.

Exact resume: the train state (params, optimizer state, base RNG, step) is
checkpointed with the number of batches consumed; the data pipeline is
deterministic for a seed, so a resumed run rebuilds it and skips that many
batches, and the step's noise comes from `fold_in(rng, step)`. An interrupted
and resumed run therefore computes the same losses as an uninterrupted one.
"""

from __future__ import annotations

import json
import logging
import os
import time

import jax
import ml_collections
import numpy as np

from pointvla_jax.config import validate_config
from pointvla_jax.data import pipeline
from pointvla_jax.data.key_map import entry_keys
from pointvla_jax.diffusion import dexvla_scheduler
from pointvla_jax.models.pointvla import pointvla_loss
from pointvla_jax.training import distributed, sharding
from pointvla_jax.training.batches import flatten_images, policy_batch
from pointvla_jax.training.checkpoints import Checkpointer, PreemptionGuard, abstract_like
from pointvla_jax.training.export import export_policy
from pointvla_jax.training.optimizer import learning_rate_schedule, log_parameter_counts, make_optimizer
from pointvla_jax.training.policy_setup import ensure_processor_dir, initial_policy, make_freeze_labels, \
    make_processor
from pointvla_jax.training.train_step import (PMAP_AXIS, diffusion_inputs, init_train_state, jit_step,
                                              make_eval_step, make_train_step, pmap_step, replicate_for_pmap,
                                              split_for_pmap)

logger = logging.getLogger(__name__)
METRICS_FILE = "metrics.jsonl"


def dataset_texts(data_config: ml_collections.ConfigDict) -> list[str]:
    """Every distinct instruction and reasoning of the datasets (to train a tiny tokenizer on)."""
    texts = set()
    for name, entry in data_config.datasets.items():
        builder, dataset_keys = entry_keys(entry, name)  # a key-mapped dataset's language key
        steps = builder.as_dataset(split="train").flat_map(lambda e: e["steps"])
        keys = [k for k in (dataset_keys.language, dataset_keys.reasoning) if k]
        for step in steps.map(lambda s: {k: s[k] for k in keys}).as_numpy_iterator():
            texts.update(step[k].decode("utf-8") for k in keys)
    return sorted(t for t in texts if t)


class MetricsLog:
    """Console lines, TensorBoard scalars and a JSON-lines file (process 0 only)."""

    def __init__(self, workdir: str, enabled: bool):
        self.enabled = enabled
        self.path = os.path.join(workdir, METRICS_FILE)
        self.writer = None
        if enabled:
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
    """Runs the training the config describes; returns {"step": last step, "workdir": ..., "export": path or None}."""
    sharding.initialize_distributed()
    validate_config(config, "train", num_devices=jax.device_count(), process_count=jax.process_count())
    workdir = os.path.abspath(config.workdir)
    is_main = jax.process_index() == 0
    os.makedirs(workdir, exist_ok=True)
    data_config = config.data
    statistics = pipeline.load_or_compute_statistics(data_config, workdir)
    processor_dir = ensure_processor_dir(config, workdir, dataset_texts(data_config) if not config.processor.path
                                         else ())
    distributed.wait_for_all_processes("processor_ready")  # process 0 trained the tiny tokenizer alone
    processor = make_processor(config, processor_dir)
    model, params = initial_policy(config, processor, jax.random.PRNGKey(config.seed))
    expert = model.config.expert
    labels = make_freeze_labels(config, params)
    counts = log_parameter_counts(params, labels, logger)
    opt = config.optimizer
    schedule = learning_rate_schedule(opt.learning_rate, config.num_steps, opt.warmup_steps, opt.decay)
    optimizer = make_optimizer(labels, schedule, opt.b1, opt.b2, opt.weight_decay, opt.clip_grad_norm or None)
    scheduler = dexvla_scheduler()
    loss_fn = lambda p, batch: pointvla_loss(model, p, None, flatten_images(batch), scheduler)
    state = init_train_state(params, optimizer, config.seed)

    parallel = config.parallel
    mesh = sharding.make_mesh(fsdp=parallel.fsdp)
    local_batch = sharding.check_global_batch(config.batch_size, mesh)
    if parallel.mode == "jit":
        shardings = sharding.state_shardings(state, mesh)
        distributed.wait_for_all_processes("state_ready")  # the first cross-process transfer follows
        state = jax.device_put(state, shardings)
        step_fn = jit_step(make_train_step(loss_fn, optimizer, labels, schedule, parallel.grad_accum_steps),
                           shardings, mesh)
        eval_fn = jax.jit(make_eval_step(loss_fn), in_shardings=(shardings.params, sharding.batch_sharding(mesh)))
        to_device = lambda batch: sharding.shard_batch(batch, mesh)
        host_state = lambda s: s
    elif parallel.mode == "pmap":
        devices = jax.local_devices()
        step_fn = pmap_step(loss_fn, optimizer, labels, schedule, parallel.grad_accum_steps)
        eval_fn = jax.pmap(make_eval_step(loss_fn, PMAP_AXIS), axis_name=PMAP_AXIS)
        state = replicate_for_pmap(state, devices)
        to_device = lambda batch: split_for_pmap(batch, len(devices))
        host_state = lambda s: jax.tree_util.tree_map(lambda x: x[0], s)
    else:
        raise ValueError(f"config.parallel.mode must be 'jit' or 'pmap', got {parallel.mode!r}")

    checkpointer = Checkpointer(workdir, save_every=config.checkpoint_every, max_to_keep=config.keep_checkpoints)
    checkpointer.write_json("config.json", json.loads(config.to_json_best_effort()))
    start_step, consumed = 0, 0
    if checkpointer.latest_step() is not None:
        restored, meta = checkpointer.restore(abstract_like(host_state(state)))
        state = jax.device_put(restored, shardings) if parallel.mode == "jit" else \
            replicate_for_pmap(restored, jax.local_devices())
        start_step, consumed = int(meta["step"]), int(meta["batches_consumed"])
        logger.info("resumed from step %d (%d batches consumed)", start_step, consumed)

    use_points = bool(expert.inject_blocks)
    train_batches = pipeline.numpy_batches(
        pipeline.make_dataset(data_config, "train", statistics).skip(consumed))
    log = MetricsLog(workdir, is_main)
    if is_main:
        logger.info("training %s params (%s frozen) for %d steps, batch %d on %d devices (%s, fsdp=%d)",
                    f"{counts['trainable']:,}", f"{counts['frozen']:,}", config.num_steps, config.batch_size,
                    mesh.size, parallel.mode, parallel.fsdp)

    base_rng = np.asarray(jax.device_get(state.rng if parallel.mode == "jit" else state.rng[0]))

    def prepare(raw: dict, key: jax.Array, index: int) -> dict:
        batch = policy_batch(raw, processor, train=True, use_points=use_points, use_reasoning=config.use_reasoning)
        noise = diffusion_inputs(key, index, config.batch_size, expert.horizon, expert.action_dim,
                                 scheduler.num_train_timesteps)
        # Every process draws the global noise and keeps its own rows.
        rows = slice(jax.process_index() * local_batch, (jax.process_index() + 1) * local_batch)
        batch.update({k: np.asarray(v)[rows] for k, v in noise.items()})
        return to_device(batch)

    def validate(step: int) -> None:
        if not config.eval_every or data_config.val_fraction == 0:
            return
        totals, count = {}, 0
        val_key = jax.random.PRNGKey(config.seed + 1)
        for index, raw in enumerate(pipeline.numpy_batches(pipeline.make_dataset(data_config, "val", statistics))):
            if index >= config.val_batches or len(raw["state"]) != local_batch:
                break  # an incomplete last batch would not split over the devices
            metrics = jax.device_get(eval_fn(state.params, prepare(raw, val_key, index)))
            metrics = host_state(metrics) if parallel.mode == "pmap" else metrics
            totals = {k: totals.get(k, 0.0) + float(v) for k, v in metrics.items()}
            count += 1
        if count:
            averaged = {k: v / count for k, v in totals.items()}
            log.write(step, "val", averaged)
            logger.info("step %d val %s", step, " ".join(f"{k}={v:.4f}" for k, v in averaged.items()))

    step = start_step
    last_time, last_step = time.perf_counter(), step
    with PreemptionGuard() as guard, _progress(config.num_steps, start_step, is_main) as progress:
        while step < config.num_steps:
            batch = prepare(next(train_batches), base_rng, step)
            state, metrics = step_fn(state, batch)
            step, consumed = step + 1, consumed + 1
            progress.update(1)
            if step % config.log_every == 0 or step == config.num_steps:
                metrics = jax.device_get(host_state(metrics) if parallel.mode == "pmap" else metrics)
                now = time.perf_counter()
                rate = (step - last_step) * config.batch_size / max(now - last_time, 1e-9)
                last_time, last_step = now, step
                record = {**{k: float(v) for k, v in metrics.items()}, "samples_per_second": rate}
                log.write(step, "train", record)
                progress.set_postfix(loss=f"{record['loss']:.4f}", samples_s=f"{rate:.1f}")
            if config.eval_every and step % config.eval_every == 0:
                validate(step)
            stop = guard.should_stop(step) or (
                config.stop_after_steps and step - start_step >= config.stop_after_steps)
            if stop or step == config.num_steps or step % config.checkpoint_every == 0:
                checkpointer.save(step, host_state(state), {"step": step, "batches_consumed": consumed}, force=True)
            if stop:
                logger.warning("stopping at step %d (preemption signal or stop_after_steps)", step)
                break
    checkpointer.close()
    export_dir = None
    if step == config.num_steps and config.export.enabled and is_main:
        export_dir = export_policy(os.path.join(workdir, "export"), model, host_state(state).params, statistics,
                                   processor_dir, dtype=config.export.dtype, config=config, step=step)
        logger.info("exported inference params to %s", export_dir)
    if is_main and os.path.exists(log.path):
        plot_metrics(workdir)
    return {"step": step, "workdir": workdir, "export": export_dir}
