"""The config boundary of `train.py` and `eval.py`: a whole config checked before any work, and derived keys.

  validate_config(config, "train", num_devices=jax.device_count(), process_count=jax.process_count())
  validate_config(config, "eval")

check every section (the run keys below, `model`, `processor`, `data`, and for evaluation `eval`)
and raise ValueError naming the key, the bad value and how to fix it. Nothing here reads a
dataset, builds a model or touches a device: `num_devices=None` skips the one check that needs
the device count (the batch split), so `train.py` can run it before `jax.distributed` starts.

A config sets each quantity once; the keys that repeat it for another section are `derived`
references (ml_collections FieldReferences), so an override of the source
(`--config.model.expert.horizon=8`) changes both. Tied keys of a training config:

  data.chunk_size            = model.expert.horizon
  data.point_cloud.point_dim = model.expert.point_dim
  data.cameras               = the cameras of processor.camera_sizes, in order
  data.batch_size, data.seed = batch_size, seed
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable

import ml_collections
from ml_collections.config_dict.config_dict import _Op

from pointvla_jax.data.pipeline import check_config_keys, get_data_config, validate_data_config
from pointvla_jax.data.processor import check_camera_sizes, check_length_buckets

MODES = ("train", "eval")
PARALLEL_MODES = ("jit", "pmap")
FREEZE_PRESETS = ("pointvla", "none")
DTYPES = ("float32", "bfloat16")
LR_DECAYS = ("cosine", "linear", "constant")
# Sections whose keys are free names (datasets, cameras, freeze globs) or dataclass fields
# (the model sizes, checked against the dataclass itself below).
_FREE_SECTIONS = ("datasets", "camera_sizes", "cameras", "text", "vision", "expert", "freeze")


def derived(source: ml_collections.FieldReference, fn: Callable, field_type: type) -> ml_collections.FieldReference:
    """A reference whose value is `fn(source's value)`, recomputed whenever the source changes.

    (`FieldReference` arithmetic keeps the source's type; this one may change it, e.g. a
    camera → size map to its tuple of cameras.)
    """
    # A partial of module-level functions, not a lambda: configs stay picklable.
    return ml_collections.FieldReference(field_type(), field_type=field_type,
                                         op=_Op(functools.partial(_apply_to_source, fn), [source]))


def _apply_to_source(fn: Callable, _unused_default, value):
    return fn(value)


def camera_names(camera_sizes) -> tuple[str, ...]:
    return tuple(camera_sizes.keys())


def tie_config_keys(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """Makes the data section's repeated keys references to their sources (the table above)."""
    config.data.chunk_size = config.model.expert.get_ref("horizon")
    config.data.point_cloud.point_dim = config.model.expert.get_ref("point_dim")
    config.data.cameras = derived(config.processor.get_ref("camera_sizes"), camera_names, tuple)
    config.data.batch_size = config.get_ref("batch_size")
    config.data.seed = config.get_ref("seed")
    return config


def get_training_config() -> ml_collections.ConfigDict:
    """The run keys of a training config (all but model, processor, data and eval), with their defaults.

      workdir            checkpoints, statistics, logs, TensorBoard events and the export go here
      num_steps          optimizer steps, >= 1
      batch_size         global, over all devices and hosts
      checkpoint_every   steps between checkpoints (>= 1; the last step is always saved)
      keep_checkpoints   how many checkpoints stay on disk
      log_every          steps between metric lines (>= 1)
      eval_every         steps between validation passes; 0: no validation
      val_batches        batches per validation pass
      init_checkpoint    a converted DexVLA or an export to start from; "": random
      use_reasoning      train the LM on "<reasoning>Next action:" answers
      stop_after_steps   stop (with a checkpoint) after this many steps in this process; 0: never
      dry_run            compile the train step from shapes, write WORKDIR/dry_run.json and exit
      optimizer.*        AdamW and its schedule: learning_rate, warmup_steps, decay (cosine, linear,
                         constant), b1, b2, weight_decay (kernels only), clip_grad_norm (0: none)
      freeze             "pointvla" (the expert frozen but its final layer), "none", or
                         {frozen: [globs], trainable: [globs]} over parameter paths
      parallel.*         mode ("jit": one program over a (data, fsdp) mesh; "pmap"), fsdp, grad_accum_steps
      export.*           enabled, dtype ("float32" or "bfloat16") of WORKDIR/export; every: also export
                         each checkpoint whose step is a multiple of it to WORKDIR/exports/step_N (0: none;
                         for learning curves through eval.py)
    """
    return ml_collections.ConfigDict(dict(
        workdir="/tmp/pointvla", num_steps=1000, batch_size=8, seed=0, checkpoint_every=1000, keep_checkpoints=3,
        log_every=50, eval_every=0, val_batches=1, init_checkpoint="", use_reasoning=True, stop_after_steps=0,
        dry_run=False,
        optimizer=dict(learning_rate=1e-4, warmup_steps=0, decay="cosine", b1=0.9, b2=0.95, weight_decay=1e-3,
                       clip_grad_norm=1.0),
        freeze="none",
        parallel=dict(mode="jit", fsdp=1, grad_accum_steps=1),
        export=dict(enabled=True, dtype="float32", every=0),
    ))


def get_model_config() -> ml_collections.ConfigDict:
    """The model and processor sections' keys with their defaults.

      model.vlm.text / .vision   fields of Qwen2VLTextConfig / Qwen2VLVisionConfig (vision's hidden_size is the LM's)
      model.expert               fields of ScaleDPConfig but `cond_dim` (the LM width)
      model.*                    fusion and loss options of PointVLAConfig
      model.remat                rematerialisation of the ViT blocks, LM layers and expert blocks: none, full, dots
      model.attention            attention implementation: xla (einsums) or dot_product_attention (jax.nn's)
      model.vision_per_image     each image attends alone in the ViT (all processor.camera_sizes equal)
      processor.path             tokenizer directory; "": a tiny tokenizer trained on the datasets' texts
      processor.camera_sizes     camera → (H, W), multiples of 28, or None (the image processor decides);
                                 empty: a prompt without images (a state-only policy)
      processor.max_length       prompt + answer tokens, the longest a batch is padded to
      processor.length_buckets   increasing lengths ending at max_length: a batch pads to the smallest that
                                 fits its longest row; (): every batch padded to max_length
      processor.tiny_vocab_size  vocabulary of that tiny tokenizer
    """
    return ml_collections.ConfigDict(dict(
        model=dict(vlm=dict(text={}, vision={}, tie_word_embeddings=True), expert={}, using_film=True,
                   llm_loss_weight=1.0, max_reasoning_tokens=16, vlm_dtype="float32", vision_per_row=False,
                   vision_per_image=False, remat="none", attention="xla"),
        processor=dict(path="", camera_sizes={}, max_length=512, length_buckets=(), tiny_vocab_size=512),
    ))


def _reference_config() -> ml_collections.ConfigDict:
    from pointvla_jax.eval.config import add_eval_keys

    reference = get_training_config()
    reference.update(get_model_config())
    reference.data = get_data_config()
    return add_eval_keys(reference)


def validate_config(config: ml_collections.ConfigDict, mode: str = "train", *, num_devices: int | None = None,
                    process_count: int = 1, check_paths: bool = True, check_data: bool = True) -> None:
    """Raises ValueError naming the first bad key of a training (`mode="train"`) or evaluation config.

    Args:
      config: a configs/*.py config with its overrides.
      mode: "train" (everything train.py reads) or "eval" (eval.py: the eval keys, the checkpoint,
        the processor and, for offline evaluation, the datasets).
      num_devices: the global device count; None skips the batch-split check.
      process_count: the number of JAX processes (hosts) the global batch is divided among.
      check_paths: whether the datasets must exist already (train.py makes the quick start's
        synthetic dataset after a first check).
      check_data: False skips the data section (a dry run reads no data).
    """
    if mode not in MODES:
        raise ValueError(f"validate_config mode: expected one of {MODES}, got {mode!r}")
    check_config_keys(config, _reference_config(), "config", skip=_FREE_SECTIONS)
    _check_model(config)
    _check_processor(config)
    _check_tied_keys(config)
    if mode == "train":
        _check_run(config, num_devices)
        if check_data:
            _check_data(config.data, process_count, check_paths)
    else:
        from pointvla_jax.eval.config import validate_eval_config

        validate_eval_config(config)
        if config.eval.mode == "offline":
            _check_data(config.data, process_count, check_paths)
        elif not config.eval.policy_server:  # a server's policy checks its prompts itself
            check_prompts_fit(config)


def _positive(section, key: str, hint: str, allow_zero: str = "", where: str = "config") -> None:
    """An integer key >= 1, or >= 0 when `allow_zero` says what 0 means."""
    value = section[key]
    low = 0 if allow_zero else 1
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        zero = f" ({allow_zero})" if allow_zero else ""
        raise ValueError(f"{where}.{key}={value!r}: must be an integer >= {low}{zero}; {hint}")


def _check_run(config, num_devices: int | None) -> None:
    if not config.workdir:
        raise ValueError("config.workdir: empty; set --config.workdir=DIR (checkpoints and the export go there)")
    _positive(config, "num_steps", "an export needs at least one trained step (pass --config.num_steps=N)")
    _positive(config, "batch_size", "pass --config.batch_size=N")
    _positive(config, "checkpoint_every", "to save only at the end, set it to num_steps")
    _positive(config, "keep_checkpoints", "how many checkpoints stay on disk")
    _positive(config, "log_every", "to log only at the end, set it to num_steps")
    _positive(config, "eval_every", "steps between validation passes", allow_zero="0: no validation")
    _positive(config, "stop_after_steps", "steps in this process before a stop", allow_zero="0: never")
    if config.eval_every:
        _positive(config, "val_batches", "batches per validation pass (or --config.eval_every=0)")
    if config.init_checkpoint and not os.path.isdir(config.init_checkpoint):
        raise ValueError(f"config.init_checkpoint: {config.init_checkpoint!r} is not a directory; pass a "
                         f"`python -m pointvla_jax.convert dexvla` output or an export (WORKDIR/export), or \"\"")

    opt = config.optimizer
    if not opt.learning_rate > 0:
        raise ValueError(f"config.optimizer.learning_rate={opt.learning_rate!r}: must be > 0")
    if opt.decay not in LR_DECAYS:
        raise ValueError(f"config.optimizer.decay={opt.decay!r}: expected one of {LR_DECAYS}")
    _positive(opt, "warmup_steps", "linear warm-up steps", allow_zero="0: none", where="config.optimizer")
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

    parallel = config.parallel
    if parallel.mode not in PARALLEL_MODES:
        raise ValueError(f"config.parallel.mode={parallel.mode!r}: expected one of {PARALLEL_MODES}")
    for key in ("fsdp", "grad_accum_steps"):
        _positive(parallel, key, "1: off", where="config.parallel")
    if parallel.mode == "pmap" and parallel.fsdp != 1:
        raise ValueError(f"config.parallel.fsdp={parallel.fsdp} with parallel.mode='pmap': pmap replicates "
                         f"the parameters on every device; use --config.parallel.mode=jit to shard them")
    if num_devices is not None:
        from pointvla_jax.training.sharding import check_batch_split, check_fsdp

        check_fsdp(parallel.fsdp, num_devices)
        check_batch_split(config.batch_size, num_devices, parallel.fsdp, parallel.grad_accum_steps)

    export = config.export
    if export.dtype not in DTYPES:
        raise ValueError(f"config.export.dtype={export.dtype!r}: expected one of {DTYPES}")
    if export.every < 0 or (export.every and export.every % config.checkpoint_every):
        raise ValueError(f"config.export.every={export.every}: expected 0 or a multiple of "
                         f"config.checkpoint_every={config.checkpoint_every} (exports are written at checkpoints)")


def model_dataclass_fields(model: ml_collections.ConfigDict) -> tuple[dict, dict, dict]:
    """The fields a config's `model` section gives Qwen2VLTextConfig, Qwen2VLVisionConfig and ScaleDPConfig
    (model.vlm.text, .vlm.vision, .expert), each checked to name only fields of its dataclass; the vision
    tower's `hidden_size` and the expert's `cond_dim` are the LM width, never set."""
    from pointvla_jax.models.config_builder import dataclass_kwargs
    from pointvla_jax.models.qwen2_vl_config import Qwen2VLTextConfig, Qwen2VLVisionConfig
    from pointvla_jax.models.scaledp import ScaleDPConfig

    return (dataclass_kwargs(Qwen2VLTextConfig, model.vlm.text, "config.model.vlm.text"),
            dataclass_kwargs(Qwen2VLVisionConfig, model.vlm.vision, "config.model.vlm.vision",
                             exclude=("hidden_size",)),
            dataclass_kwargs(ScaleDPConfig, model.expert, "config.model.expert", exclude=("cond_dim",)))


def _check_model(config) -> None:
    from pointvla_jax.models.attention import check_attention_implementation
    from pointvla_jax.models.config_builder import scaledp_config_from_fields
    from pointvla_jax.models.remat import check_remat_policy

    model = config.model
    _, _, expert_fields = model_dataclass_fields(model)
    try:  # ScaleDPConfig's own checks (heads dividing the width, inject/skip blocks inside the expert)
        scaledp_config_from_fields(expert_fields, "config.model.expert")
    except ValueError as error:
        raise ValueError(f"config.model.expert: {error}") from None
    expert = model.expert
    if expert.get("horizon", 1) < 1:
        raise ValueError(f"config.model.expert.horizon={expert.horizon}: must be >= 1 (the action chunk length)")
    check_remat_policy(model.remat, "config.model.remat")
    check_attention_implementation(model.attention, "config.model.attention")
    for key, dtype in (("config.model.vlm_dtype", model.vlm_dtype), ("config.model.expert.dtype",
                                                                      expert.get("dtype", "float32"))):
        if dtype not in DTYPES:
            raise ValueError(f"{key}={dtype!r}: expected one of {DTYPES}")


def _check_processor(config) -> None:
    processor = config.processor
    # Empty camera_sizes: a prompt without images (configs/sim_state.py, the state-only reference).
    check_camera_sizes(processor.camera_sizes, where="config.processor.camera_sizes")
    if isinstance(processor.max_length, bool) or not isinstance(processor.max_length, int) \
            or processor.max_length < 1:
        raise ValueError(f"config.processor.max_length={processor.max_length!r}: must be a positive integer")
    check_length_buckets(processor.length_buckets, processor.max_length)
    sizes = {tuple(size) if size else None for size in processor.camera_sizes.values()}
    if config.model.get("vision_per_image") and (len(sizes) > 1 or None in sizes):
        raise ValueError(f"config.model.vision_per_image=True needs one fixed size for every camera, "
                         f"config.processor.camera_sizes is {dict(processor.camera_sizes)}: give them all the same "
                         "(H, W), or set config.model.vision_per_image=False")
    if processor.path and not os.path.isdir(processor.path):
        raise ValueError(f"config.processor.path: {processor.path!r} is not a directory; pass the tokenizer "
                         f"directory of the checkpoint, or \"\" to train a tiny tokenizer on the datasets")


def _check_tied_keys(config) -> None:
    """Tied keys set apart (a config file assigning both) must still agree."""
    expert, data = config.model.expert, config.data
    pairs = [("data.chunk_size", data.chunk_size, "model.expert.horizon", expert.get("horizon")),
             ("data.point_cloud.point_dim", data.point_cloud.point_dim, "model.expert.point_dim",
              expert.get("point_dim")),
             ("data.cameras", tuple(data.cameras), "processor.camera_sizes",
              camera_names(config.processor.camera_sizes))]
    for derived_key, value, source_key, source in pairs:
        if source is not None and value != source:
            raise ValueError(f"config.{derived_key}={value!r} but config.{source_key} gives {source!r}: "
                             f"set only config.{source_key} (the other follows it)")


def _check_data(data, process_count: int, check_paths: bool) -> None:
    from pointvla_jax.data.paths import check_dataset_dir

    if check_paths:  # first: an unset path is the commonest mistake, and the pipeline's first read
        for name, entry in data.datasets.items():
            path = entry.get("path", "") if isinstance(entry, (dict, ml_collections.ConfigDict)) else ""
            try:
                check_dataset_dir(path, f"config.data.datasets.{name}.path")
            except FileNotFoundError as error:
                raise ValueError(f"{error}; pass --config.data.datasets.{name}.path=NAME/VERSION") from None
    validate_data_config(data, process_count)


def check_prompts_fit(config) -> None:
    """Closed-loop evaluation: each task's prompt, tokenized by the checkpoint's tokenizer, fits max_length."""
    import numpy as np

    from pointvla_jax.data.processor import VLAProcessor
    from pointvla_jax.policy.export import PROCESSOR_DIR, spec_from_config
    from pointvla_jax.sim.tasks import TASKS

    tokenizer_dir = os.path.join(config.checkpoint, PROCESSOR_DIR)
    if not os.path.isdir(tokenizer_dir):
        raise ValueError(f"config.checkpoint: {config.checkpoint!r} has no {PROCESSOR_DIR}/ (its tokenizer); "
                         f"pass an export directory (WORKDIR/export)")
    sizes = spec_from_config(config, injects_points=False).cameras  # as the export gives them to its processor
    processor = VLAProcessor(tokenizer_dir, sizes, max_length=1 << 30)
    image = np.zeros((*config.eval.sim.image_size, 3), np.uint8)
    for task in config.eval.sim.tasks:
        if task not in TASKS:
            raise ValueError(f"config.eval.sim.tasks: unknown task {task!r}; expected some of {sorted(TASKS)}")
        batch = processor([{camera: image for camera in sizes}], [TASKS[task].instruction])
        length = int(batch["attention_mask"].sum())
        if length > config.processor.max_length:
            raise ValueError(
                f"config.eval.sim.tasks: the prompt of {task!r} is {length} tokens with this checkpoint's tokenizer, "
                f"over config.processor.max_length={config.processor.max_length}; pass "
                f"--config.processor.max_length={length} or leave {task!r} out of --config.eval.sim.tasks")
