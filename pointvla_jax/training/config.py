"""The run keys of a training config (all but the model, processor, data and eval sections), and their checks.

  workdir            checkpoints, statistics, logs, TensorBoard events and the export go here
  num_steps          optimizer steps, >= 1
  batch_size         global, over all devices and hosts
  seed               parameter init, data order, diffusion noise
  checkpoint_every   steps between checkpoints (>= 1; the last step is always saved)
  keep_checkpoints   how many checkpoints stay on disk
  log_every          steps between metric lines (>= 1)
  eval_every         steps between validation passes; 0: no validation
  val_batches        batches per validation pass
  init_checkpoint    a converted DexVLA or an export to start from; "": random
  use_reasoning      train the LM on "<reasoning>Next action:" answers
  stop_after_steps   stop (with a checkpoint) after this many steps in this process; 0: never
  dry_run            compile the train step from shapes, write WORKDIR/dry_run.json and exit
  device_memory_gib  the memory of one device (e.g. 24): the dry run says whether the step fits and what to
                     change if not; 0: not checked
  optimizer.*        AdamW and its schedule: learning_rate, warmup_steps, decay (cosine, linear,
                     constant), b1, b2, weight_decay (kernels only), clip_grad_norm (0: none)
  freeze             "pointvla" (the expert frozen but its final layer), "none", or
                     {frozen: [globs], trainable: [globs]} over parameter paths
  frozen_param_dtype what frozen leaves are stored in: "float32" or "bfloat16" (trainable leaves and their
                     Adam moments are float32 whatever it says)
  parallel.*         mode ("jit": one program over a (data, fsdp) mesh; "pmap"), fsdp, grad_accum_steps
  export.*           enabled, dtype ("float32" or "bfloat16") of WORKDIR/export; every: also export
                     each checkpoint whose step is a multiple of it to WORKDIR/exports/step_N (0: none;
                     for learning curves through eval.py); merge_lora: write LoRA adapters merged into the
                     LM kernels (default) or apart
"""

from __future__ import annotations

import os

import ml_collections

from pointvla_jax.core.config_checks import check_integer
from pointvla_jax.policy.export import EXPORT_DTYPES
from pointvla_jax.training.optimizer import FREEZE_PRESETS, FROZEN_PARAM_DTYPES, LR_DECAYS
from pointvla_jax.training.parallel import MODES as PARALLEL_MODES


def get_training_config() -> ml_collections.ConfigDict:
    """The run keys of a training config (the table above) with their defaults."""
    return ml_collections.ConfigDict(dict(
        workdir="/tmp/pointvla", num_steps=1000, batch_size=8, seed=0, checkpoint_every=1000, keep_checkpoints=3,
        log_every=50, eval_every=0, val_batches=1, init_checkpoint="", use_reasoning=True, stop_after_steps=0,
        dry_run=False, device_memory_gib=0.0,
        optimizer=dict(learning_rate=1e-4, warmup_steps=0, decay="cosine", b1=0.9, b2=0.95, weight_decay=1e-3,
                       clip_grad_norm=1.0),
        freeze="none", frozen_param_dtype="float32",
        parallel=dict(mode="jit", fsdp=1, grad_accum_steps=1),
        export=dict(enabled=True, dtype="float32", every=0, merge_lora=True),
    ))


def validate_training_config(config: ml_collections.ConfigDict) -> None:
    """Raises ValueError naming the first bad run key of a training config. The split of the batch over the
    devices needs the device count: `check_device_split`, once jax knows it."""
    if not config.workdir:
        raise ValueError("config.workdir: empty; set --config.workdir=DIR (checkpoints and the export go there)")
    check_integer(config, "num_steps", "config",
                  "an export needs at least one trained step (pass --config.num_steps=N)")
    check_integer(config, "batch_size", "config", "pass --config.batch_size=N")
    check_integer(config, "checkpoint_every", "config", "to save only at the end, set it to num_steps")
    check_integer(config, "keep_checkpoints", "config", "how many checkpoints stay on disk")
    check_integer(config, "log_every", "config", "to log only at the end, set it to num_steps")
    check_integer(config, "eval_every", "config", "steps between validation passes", minimum=0,
                  meaning="0: no validation")
    check_integer(config, "stop_after_steps", "config", "steps in this process before a stop", minimum=0,
                  meaning="0: never")
    if config.eval_every:
        check_integer(config, "val_batches", "config", "batches per validation pass (or --config.eval_every=0)")
    # A dry run reads no checkpoint (its sizes come from config.model), so one not on this host is fine.
    if config.init_checkpoint and not config.dry_run and not os.path.isdir(config.init_checkpoint):
        raise ValueError(f"config.init_checkpoint: {config.init_checkpoint!r} is not a directory; pass a "
                         f"`python -m pointvla_jax.convert dexvla` output or an export (WORKDIR/export), or \"\"")

    opt = config.optimizer
    if not opt.learning_rate > 0:
        raise ValueError(f"config.optimizer.learning_rate={opt.learning_rate!r}: must be > 0")
    if opt.decay not in LR_DECAYS:
        raise ValueError(f"config.optimizer.decay={opt.decay!r}: expected one of {LR_DECAYS}")
    check_integer(opt, "warmup_steps", "config.optimizer", "linear warm-up steps", minimum=0, meaning="0: none")
    if opt.clip_grad_norm < 0 or opt.weight_decay < 0:
        raise ValueError(f"config.optimizer: clip_grad_norm ({opt.clip_grad_norm}) and weight_decay "
                         f"({opt.weight_decay}) must be >= 0 (0: off)")

    freeze = config.freeze
    if isinstance(freeze, ml_collections.ConfigDict):
        unknown = sorted(set(freeze.keys()) - {"frozen", "trainable"})
        if unknown:
            raise ValueError(f"config.freeze: unknown keys {unknown}; a freeze section has `frozen` and "
                             f"`trainable` (lists of parameter-path globs)")
    elif freeze not in FREEZE_PRESETS:
        raise ValueError(f"config.freeze={freeze!r}: expected one of {FREEZE_PRESETS} or a section "
                         f"{{frozen: [globs], trainable: [globs]}}")

    if not config.device_memory_gib >= 0:
        raise ValueError(f"config.device_memory_gib={config.device_memory_gib!r}: the memory of one device in GiB "
                         "(0: not checked)")
    if config.frozen_param_dtype not in FROZEN_PARAM_DTYPES:
        raise ValueError(f"config.frozen_param_dtype={config.frozen_param_dtype!r}: expected one of "
                         f"{FROZEN_PARAM_DTYPES}")

    parallel = config.parallel
    if parallel.mode not in PARALLEL_MODES:
        raise ValueError(f"config.parallel.mode={parallel.mode!r}: expected one of {PARALLEL_MODES}")
    for key in ("fsdp", "grad_accum_steps"):
        check_integer(parallel, key, "config.parallel", "1: off")
    if parallel.mode == "pmap" and parallel.fsdp != 1:
        raise ValueError(f"config.parallel.fsdp={parallel.fsdp} with parallel.mode='pmap': pmap replicates "
                         f"the parameters on every device; use --config.parallel.mode=jit to shard them")

    export = config.export
    if export.dtype not in EXPORT_DTYPES:
        raise ValueError(f"config.export.dtype={export.dtype!r}: expected one of {EXPORT_DTYPES}")
    if export.every < 0 or (export.every and export.every % config.checkpoint_every):
        raise ValueError(f"config.export.every={export.every}: expected 0 or a multiple of "
                         f"config.checkpoint_every={config.checkpoint_every} (exports are written at checkpoints)")


def check_device_split(config: ml_collections.ConfigDict, num_devices: int, process_count: int = 1) -> None:
    """`parallel.fsdp` divides the devices, and the global batch splits over the hosts, the devices and the
    accumulation micro-batches; raises ValueError naming the setting otherwise."""
    from pointvla_jax.training.sharding import check_batch_split, check_fsdp

    parallel = config.parallel
    if config.batch_size % process_count:
        raise ValueError(f"config.batch_size={config.batch_size}: must be a multiple of the {process_count} hosts "
                         f"(each feeds batch_size / hosts rows)")
    check_fsdp(parallel.fsdp, num_devices)
    check_batch_split(config.batch_size, num_devices, parallel.fsdp, parallel.grad_accum_steps)
