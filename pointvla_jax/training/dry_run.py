"""Size a training run without running it: the train step compiled from shapes alone, with XLA's memory and FLOPs.

    python train.py --config configs/pointvla.py --config.dry_run=true --config.parallel.fsdp=8

builds the train state abstractly (`jax.eval_shape`: nothing is materialised), takes
every batch shape from the config (the sequence at `processor.max_length`, the longest
a batch can be padded to; images at `processor.camera_sizes`), compiles the real train
step (`train_step.make_train_step`, the shardings of `sharding.state_shardings`) for
the current devices and mesh, and writes WORKDIR/dry_run.json:

  devices            number of devices of the mesh (or of pmap)
  mesh               {"data": ..., "fsdp": ...} (jit) or {"devices": ...} (pmap)
  global_batch, seq_len
  params, trainable_params
  per_device_bytes   {arguments, outputs, temp, aliased, total}; total = arguments + outputs + temp - aliased
  per_device_parts   the same total by role: frozen_params, trainable_params, optimizer_state (the
                     train state's shards on one device, from its shardings), batch, and
                     activations_and_temp (XLA's temp: activations kept for the backward pass and scratch)
  fits               with config.device_memory_gib > 0: {device_memory_gib, fits, advice}; advice lists
                     the changes that cut the largest parts (batch, remat, LoRA / a frozen VLM, fsdp)
  flops_per_step     XLA's count for the whole step over all devices (per device x devices)
  flops_per_device
  analytic_flops_per_step  6 N tokens for trained, 4 N tokens for frozen parameters (`analytic_flops`)
  compile_seconds (wall), compile_cpu_seconds (this process's CPU time: comparable on a shared host),
  mode, platform, grad_accum_steps, xla_flags (the XLA_FLAGS it compiled under)

No dataset, tokenizer or checkpoint is read. The text vocabulary is
`model.vlm.text.vocab_size` when the config names it (the paper configs: Qwen2-VL's
151936), else `processor.tiny_vocab_size` (the tiny tokenizer a run without
`processor.path` trains). Forced host devices size an accelerator run from a CPU host:
`XLA_FLAGS=--xla_force_host_platform_device_count=8 JAX_PLATFORMS=cpu`.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from pointvla_jax.data.processor import check_length_buckets
from pointvla_jax.data.tokenizer import SPECIAL_TOKENS
from pointvla_jax.models.pointvla import PointVLA, pointvla_loss_terms
from pointvla_jax.models.sampling import expert_scheduler
from pointvla_jax.policy.batches import flatten_images
from pointvla_jax.training import sharding
from pointvla_jax.training.dry_run_flags import KEEP_REMAT_FLAG
from pointvla_jax.training.initial_state import random_params, training_setup
from pointvla_jax.training.optimizer import FROZEN, count_parameters
from pointvla_jax.training.parallel import MODES, JitPlacement, PmapPlacement
from pointvla_jax.training.policy_setup import policy_config

logger = logging.getLogger(__name__)

DRY_RUN_FILE = "dry_run.json"
# Qwen2-VL's own ids of the special tokens (tokenizer.json of Qwen2-VL-2B), for a vocabulary that large.
QWEN2_VL_VOCAB_SIZE = 151936
QWEN2_VL_SPECIAL_IDS = {token: 151643 + i for i, token in enumerate(SPECIAL_TOKENS)}
# Qwen2-VL patches: 14 pixels, 2 frames (a still image is repeated), 3 channels, 2x2 merged.
PATCH, TEMPORAL_PATCH, CHANNELS = 14, 2, 3


@dataclasses.dataclass(frozen=True)
class ConfigVocabulary:
    """What `policy_config` reads of a tokenizer, from the config alone: its size and the special-token ids.

    The ids are those of Qwen2-VL's tokenizer for its full vocabulary and those of the tiny
    tokenizer (special tokens first) otherwise; no shape depends on them.
    """

    size: int

    def __len__(self) -> int:
        return self.size

    def convert_tokens_to_ids(self, token: str) -> int:
        if token not in SPECIAL_TOKENS:
            raise KeyError(f"{token!r} is not a special token of Qwen2-VL")
        if self.size >= QWEN2_VL_VOCAB_SIZE:
            return QWEN2_VL_SPECIAL_IDS[token]
        return SPECIAL_TOKENS.index(token)


@dataclasses.dataclass(frozen=True)
class ConfigProcessor:
    """The processor attributes `policy_config` reads, without tokenizer files."""

    tokenizer: ConfigVocabulary

    @property
    def pad_token_id(self) -> int:
        return self.tokenizer.convert_tokens_to_ids("<|endoftext|>")


def config_vocab_size(config: ml_collections.ConfigDict) -> int:
    text = config.model.vlm.text
    size = text.get("vocab_size") or (0 if config.processor.path else config.processor.tiny_vocab_size)
    if not size:
        raise ValueError("dry run: the vocabulary size is not in the config; set --config.model.vlm.text.vocab_size "
                         f"(Qwen2-VL: {QWEN2_VL_VOCAB_SIZE}) or leave config.processor.path empty (tiny tokenizer of "
                         "config.processor.tiny_vocab_size)")
    if size < len(SPECIAL_TOKENS):
        raise ValueError(f"dry run: vocabulary of {size} tokens is smaller than Qwen2-VL's {len(SPECIAL_TOKENS)} "
                         "special tokens (config.model.vlm.text.vocab_size / config.processor.tiny_vocab_size)")
    return int(size)


def image_patches(config: ml_collections.ConfigDict) -> list[tuple[int, int, int]]:
    """The (t, h, w) patch grid of every camera, in `processor.camera_sizes` order, as the processor makes it."""
    grids = []
    for camera, size in config.processor.camera_sizes.items():
        if not size:
            raise ValueError(f"dry run: config.processor.camera_sizes.{camera} is unset; give it (height, width) "
                             "so the image size does not depend on the data")
        height, width = size
        grids.append((1, height // PATCH, width // PATCH))
    return grids


def abstract_batch(config: ml_collections.ConfigDict, batch_size: int, seq_len: int) -> dict[str, jax.ShapeDtypeStruct]:
    """The shapes and dtypes of a training batch as the loop feeds it to the step (`policy_batch`'s).

    input_ids, attention_mask, labels (B, L) int32; pixel_values (B, P, 1176) f32;
    image_grid_thw (B, cameras, 3) int32; state (B, S) f32; actions (B, T, A) f32;
    is_pad (B, T) bool; with injection blocks
    points (B, N, point_dim) f32 and points_mask (B, N) bool.
    """
    expert = config.model.expert
    grids = image_patches(config)
    patches = sum(t * h * w for t, h, w in grids)
    spec = jax.ShapeDtypeStruct
    chunk = (batch_size, expert.horizon, expert.action_dim)
    tokens = (batch_size, seq_len)
    batch = dict(input_ids=spec(tokens, jnp.int32), attention_mask=spec(tokens, jnp.int32),
                 labels=spec(tokens, jnp.int32),
                 pixel_values=spec((batch_size, patches, CHANNELS * TEMPORAL_PATCH * PATCH * PATCH), jnp.float32),
                 image_grid_thw=spec((batch_size, len(grids), 3), jnp.int32),
                 state=spec((batch_size, expert.state_dim), jnp.float32), actions=spec(chunk, jnp.float32),
                 is_pad=spec(chunk[:2], jnp.bool_))
    if expert.inject_blocks:
        points = config.data.point_cloud.num_points
        batch.update(points=spec((batch_size, points, expert.point_dim), jnp.float32),
                     points_mask=spec((batch_size, points), jnp.bool_))
    return batch


# Parameter paths applied once per sample, not per token (their input is a per-sample vector).
PER_SAMPLE_PATHS = ("fusion/", "expert/combine/", "expert/t_embedder/", "expert/cond_obs_emb/", "adaLN_modulation",
                    "expert/injector/point_proj/")
# No matmul: looked up or added.
NO_MATMUL_PATHS = ("expert/pos_embed",)


def tokens_per_sample(path: str, config: ml_collections.ConfigDict, seq_len: int) -> int:
    """How many input vectors a parameter multiplies, per sample: patches, text tokens, action or point tokens."""
    if any(p in path for p in NO_MATMUL_PATHS):
        return 0
    if path == "vlm/model/embed_tokens/embedding" and not config.model.vlm.tie_word_embeddings:
        return 0  # a lookup; the untied lm_head is counted on its own
    if any(p in path for p in PER_SAMPLE_PATHS):
        return 1
    patches = sum(t * h * w for t, h, w in image_patches(config))
    if path.startswith("vlm/visual/merger/"):
        return patches // 4  # the 2x2 merge runs on merged tokens
    if path.startswith("vlm/visual/"):
        return patches
    if path.startswith("vlm/"):
        return seq_len  # LM layers and the (tied) head on every position
    if path.startswith("expert/injector/point_encoder/"):
        return config.data.point_cloud.num_points
    return config.model.expert.horizon


# Expert modules that run before its first block: nothing of the expert is upstream of them.
EXPERT_INPUT_PATHS = ("expert/x_embedder/", "expert/t_embedder/", "expert/combine/", "expert/cond_obs_emb/",
                      "expert/pos_embed")


def _before_injection(path: str, first_injected: int) -> bool:
    """Whether an expert parameter acts before the first block that anything trained can follow."""
    if path.startswith(EXPERT_INPUT_PATHS):
        return True
    if path.startswith("expert/blocks_"):
        return int(path.split("/")[1].removeprefix("blocks_")) < first_injected
    return False


def analytic_flops(config: ml_collections.ConfigDict, params, labels, batch_size: int, seq_len: int) -> float:
    """6 N tokens for trained parameters (forward + both backward matmuls), 4 N tokens for frozen ones that a
    backward pass crosses (forward + the backward through activations, towards a trained parameter upstream),
    2 N tokens for frozen ones with nothing trained upstream (forward only: the frozen VLM and fusion of
    `inject_only`, and the expert's blocks before its first injected one); attention scores not included."""
    from pointvla_jax.training.optimizer import param_paths

    paths = jax.tree_util.tree_leaves(param_paths(params))
    leaves = jax.tree_util.tree_leaves(params)
    frozen = [label == FROZEN for label in jax.tree_util.tree_leaves(labels)]
    injected = config.model.expert.get("inject_blocks", ()) or ()
    first_injected = min(injected) if injected else config.model.expert.get("depth", 0)
    vlm_side_trains = any(not f and p.startswith(("vlm/", "fusion/")) for p, f in zip(paths, frozen))
    expert_inputs_train = any(not f and _before_injection(p, first_injected) for p, f in zip(paths, frozen))

    def forward_only(path: str) -> bool:
        if vlm_side_trains:
            return False
        return path.startswith(("vlm/", "fusion/")) or (not expert_inputs_train
                                                         and _before_injection(path, first_injected))

    total = 0.0
    for path, leaf, is_frozen in zip(paths, leaves, frozen):
        passes = (2 if forward_only(path) else 4) if is_frozen else 6
        total += passes * float(np.prod(leaf.shape)) * tokens_per_sample(path, config, seq_len)
    return total * batch_size


def _with_sharding(tree, shardings):
    return jax.tree_util.tree_map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), tree, shardings)


def _stacked(tree, devices: int, split: bool):
    """pmap's view: a leading device axis; `split` divides the batch axis over it, otherwise leaves are replicated."""
    def stack(x):
        if split:
            if x.shape[0] % devices:
                raise ValueError(f"batch_size={x.shape[0]} is not divisible by the {devices} pmap devices")
            return jax.ShapeDtypeStruct((devices, x.shape[0] // devices, *x.shape[1:]), x.dtype)
        return jax.ShapeDtypeStruct((devices, *x.shape), x.dtype)
    return jax.tree_util.tree_map(stack, tree)


def _flops(compiled) -> float:
    costs = compiled.cost_analysis()
    if isinstance(costs, (list, tuple)):  # older jax: one dict per program
        costs = costs[0] if costs else {}
    return float((costs or {}).get("flops", 0.0))


def _device_bytes(leaf) -> int:
    """Bytes of one device's shard of a ShapeDtypeStruct (its whole size without a sharding)."""
    shape = leaf.sharding.shard_shape(leaf.shape) if getattr(leaf, "sharding", None) is not None else leaf.shape
    return int(np.prod(shape, dtype=np.int64)) * jnp.dtype(leaf.dtype).itemsize


def memory_parts(state, labels, batch, temp_bytes: int) -> dict[str, int]:
    """Per-device bytes by role: frozen and trainable params (by the freeze labels), the optimizer state, the
    batch and XLA's temp; `state` and `batch` ShapeDtypeStructs with their shardings (one device's view for pmap)."""
    frozen = trainable = 0
    for leaf, label in zip(jax.tree_util.tree_leaves(state.params), jax.tree_util.tree_leaves(labels)):
        if label == FROZEN:
            frozen += _device_bytes(leaf)
        else:
            trainable += _device_bytes(leaf)
    return dict(frozen_params=frozen, trainable_params=trainable,
                optimizer_state=sum(_device_bytes(x) for x in jax.tree_util.tree_leaves(state.opt_state)),
                batch=sum(_device_bytes(x) for x in jax.tree_util.tree_leaves(batch)),
                activations_and_temp=int(temp_bytes))


def fit_advice(config: ml_collections.ConfigDict, parts: dict[str, int], total: int, limit_gib: float,
               devices: int) -> list[str]:
    """What to change so the step fits `limit_gib` per device, largest part first; [] when it fits."""
    gib = 1 << 30
    if total <= limit_gib * gib:
        return []
    advice = []
    per_device = config.batch_size // max(devices, 1)
    temp = parts["activations_and_temp"]
    if temp > 0.25 * total and per_device > 1:
        advice.append(f"lower --config.batch_size (now {config.batch_size}, {per_device} per device; activations "
                      f"and temp are {temp / gib:.1f} GiB and shrink about in proportion), or keep the batch with "
                      f"--config.parallel.grad_accum_steps=N")
    if temp > 0.25 * total and config.model.remat != "full":
        advice.append(f"--config.model.remat={'dots' if config.model.remat == 'none' else 'full'} (recompute the "
                      f"blocks' activations in the backward pass; now {config.model.remat!r})")
    state = parts["trainable_params"] + parts["optimizer_state"]
    if state > 0.25 * total:
        advice.append(f"train fewer parameters: trained weights and their Adam moments take {state / gib:.1f} GiB; "
                      "configs/pointvla.py:lora (LoRA on the LM, VLM frozen) or :inject_only (the paper's stage)")
    if parts["frozen_params"] > 0.2 * total and config.frozen_param_dtype != "bfloat16":
        advice.append(f"--config.frozen_param_dtype=bfloat16 (frozen params take {parts['frozen_params'] / gib:.1f} "
                      "GiB in float32)")
    if devices > 1 and config.parallel.fsdp < devices:
        advice.append(f"--config.parallel.fsdp={devices} (shard params and moments over all {devices} devices)")
    return advice or [f"no single change is enough: the step needs {total / gib:.1f} GiB per device"]


def fit_report(config: ml_collections.ConfigDict, parts: dict[str, int], total: int, devices: int,
               limit: float | None = None) -> dict | None:
    """{device_memory_gib, fits, advice} for a limit > 0 (`limit`, else `config.device_memory_gib`), else None."""
    limit = float(config.get("device_memory_gib", 0) or 0) if limit is None else float(limit)
    if limit <= 0:
        return None
    advice = fit_advice(config, parts, total, limit, devices)
    return dict(device_memory_gib=limit, fits=not advice, advice=advice)


def fit_message(report: dict, total: int) -> str:
    """One line for the log (and for a run refused up front)."""
    gib = 1 << 30
    if report["fits"]:
        return f"fits: {total / gib:.2f} GiB per device of {report['device_memory_gib']:g} GiB"
    return (f"does not fit: {total / gib:.2f} GiB per device > {report['device_memory_gib']:g} GiB; try: "
            + "; ".join(report["advice"]))


class MemoryPlanError(ValueError):
    """The train step needs more memory per device than `config.device_memory_gib`."""


def device_memory_gib(config: ml_collections.ConfigDict, device=None) -> float:
    """The memory one device has for the step, in GiB: `config.device_memory_gib` when set, else what the
    accelerator's allocator reports it may use (`memory_stats()["bytes_limit"]`: on a GPU, after
    XLA_PYTHON_CLIENT_MEM_FRACTION); 0 (unknown) on CPU or where the backend reports nothing."""
    if config.get("device_memory_gib", 0):
        return float(config.device_memory_gib)
    device = device or jax.local_devices()[0]
    if device.platform == "cpu":
        return 0.0
    try:
        stats = device.memory_stats() or {}
    except Exception:  # noqa: BLE001 - backends without allocator statistics raise various errors
        return 0.0
    return float(stats.get("bytes_limit", 0)) / (1 << 30)


def memory_plan(config: ml_collections.ConfigDict, step, placement: JitPlacement, setup) -> dict:
    """{total, parts, devices}: XLA's per-device bytes of `step` (the loop's jitted train step) compiled for the
    abstract state and the longest batch (`processor.max_length`), and their split by role (`memory_parts`)."""
    mesh = placement.mesh
    batch = abstract_batch(config, config.batch_size, config.processor.max_length)
    batch = _with_sharding(batch, jax.tree_util.tree_map(lambda _: sharding.batch_sharding(mesh), batch))
    state = placement.abstract_state(setup.abstract_state)
    memory = step.lower(state, batch).compile().memory_analysis()
    total = int(memory.argument_size_in_bytes + memory.output_size_in_bytes + memory.temp_size_in_bytes
                - memory.alias_size_in_bytes)
    return dict(total=total, parts=memory_parts(state, setup.labels, batch, int(memory.temp_size_in_bytes)),
                devices=mesh.size)


def check_memory_plan(config: ml_collections.ConfigDict, step, placement: JitPlacement, setup,
                      limit_gib: float | None = None, plan: dict | None = None) -> dict | None:
    """Before a real run: raises MemoryPlanError with the dry run's advice when the step's `memory_plan` (`plan`,
    else compiled here) cannot fit `limit_gib` (default `device_memory_gib(config)`); returns the fit report
    otherwise (None: no limit known, and nothing compiled)."""
    limit = device_memory_gib(config) if limit_gib is None else float(limit_gib)
    if limit <= 0:
        return None
    plan = plan or memory_plan(config, step, placement, setup)
    report = fit_report(config, plan["parts"], plan["total"], plan["devices"], limit)
    source = (f"config.device_memory_gib={limit:g}" if config.get("device_memory_gib", 0)
              else f"the device's {limit:.1f} GiB (set --config.device_memory_gib to override)")
    if not report["fits"]:
        raise MemoryPlanError(f"{source}: the train step " + fit_message(report, plan["total"]))
    logger.info("memory plan: %s", fit_message(report, plan["total"]))
    return report


def warn_if_cpu_drops_remat(remat: str) -> None:
    flag_set = KEEP_REMAT_FLAG in os.environ.get("XLA_FLAGS", "")
    if remat != "none" and jax.devices()[0].platform == "cpu" and not flag_set:
        logger.warning("dry run: config.model.remat=%r on CPU without XLA_FLAGS=%s: XLA:CPU drops the "
                       "rematerialisation, so memory and FLOPs are those of remat='none'", remat, KEEP_REMAT_FLAG)


def dry_run(config: ml_collections.ConfigDict) -> dict:
    """Compiles the config's train step from shapes and writes WORKDIR/dry_run.json; returns its contents."""
    start, start_cpu = time.perf_counter(), time.process_time()
    if config.init_checkpoint:
        logger.warning("dry run: sizes come from config.model, not from init_checkpoint %s (not read)",
                       config.init_checkpoint)
    policy_cfg = policy_config(config, ConfigProcessor(ConfigVocabulary(config_vocab_size(config))))
    warn_if_cpu_drops_remat(policy_cfg.remat)
    model = PointVLA(policy_cfg)
    # The loop's abstract state (training/initial_state.py), for a from-scratch init.
    setup = training_setup(config, model, random_params(policy_cfg, jax.random.PRNGKey(config.seed)))
    params, labels, optimizer, schedule = setup.abstract_params, setup.labels, setup.optimizer, setup.schedule
    state = setup.abstract_state
    counts = count_parameters(params, labels)
    scheduler = expert_scheduler(model.config.expert)
    loss_fn = lambda p, batch, keys: pointvla_loss_terms(model, p, flatten_images(batch), keys, scheduler)
    # The longest a batch is padded to: processor.max_length, the last of its length buckets.
    seq_len = config.processor.max_length
    check_length_buckets(config.processor.get("length_buckets", ()), seq_len)
    batch = abstract_batch(config, config.batch_size, seq_len)
    parallel = config.parallel

    if parallel.mode == "jit":
        mesh = sharding.make_mesh(fsdp=parallel.fsdp)
        sharding.check_global_batch(config.batch_size, mesh)
        placement = JitPlacement(mesh, state)
        step = placement.train_step(loss_fn, optimizer, labels, schedule, parallel.grad_accum_steps)
        args = (placement.abstract_state(state),
                _with_sharding(batch, jax.tree_util.tree_map(lambda _: sharding.batch_sharding(mesh), batch)))
        devices, layout = mesh.size, {axis: int(n) for axis, n in mesh.shape.items()}
        device_state, device_batch = args
    elif parallel.mode == "pmap":
        devices = jax.local_device_count()
        step = PmapPlacement().train_step(loss_fn, optimizer, labels, schedule, parallel.grad_accum_steps)
        args = (_stacked(state, devices, split=False), _stacked(batch, devices, split=True))
        layout = {"devices": devices}
        # One device's view: the whole state (replicated) and its share of the batch.
        device_state, device_batch = state, jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype),
                                                                   args[1])
    else:
        raise ValueError(f"config.parallel.mode must be one of {MODES}, got {parallel.mode!r}")
    logger.info("dry run: compiling the train step (%s params, batch %d, sequence %d) for %d devices %s",
                f"{counts['total']:,}", config.batch_size, seq_len, devices, layout)
    compiled = step.lower(*args).compile()
    memory = compiled.memory_analysis()
    sizes = dict(arguments=int(memory.argument_size_in_bytes), outputs=int(memory.output_size_in_bytes),
                 temp=int(memory.temp_size_in_bytes), aliased=int(memory.alias_size_in_bytes))
    sizes["total"] = sizes["arguments"] + sizes["outputs"] + sizes["temp"] - sizes["aliased"]
    parts = memory_parts(device_state, labels, device_batch, sizes["temp"])
    fits = fit_report(config, parts, sizes["total"], devices)
    # jit (SPMD) and pmap both compile one device's program: XLA's count is per device.
    per_device = _flops(compiled)
    report = dict(mode=parallel.mode, devices=devices, mesh=layout,
                  platform=jax.devices()[0].platform, global_batch=config.batch_size, seq_len=seq_len,
                  grad_accum_steps=parallel.grad_accum_steps, params=counts["total"],
                  trainable_params=counts["trainable"], per_device_bytes=sizes, per_device_parts=parts,
                  flops_per_step=per_device * devices, flops_per_device=per_device,
                  analytic_flops_per_step=analytic_flops(config, params, labels, config.batch_size, seq_len),
                  compile_seconds=round(time.perf_counter() - start, 1),
                  compile_cpu_seconds=round(time.process_time() - start_cpu, 1),
                  xla_flags=os.environ.get("XLA_FLAGS", ""))
    if fits is not None:
        report["fits"] = fits
    if jax.process_index() == 0:
        workdir = os.path.abspath(config.workdir)
        os.makedirs(workdir, exist_ok=True)
        with open(os.path.join(workdir, DRY_RUN_FILE), "w") as handle:
            json.dump(report, handle, indent=2)
        print(json.dumps(report, indent=2))
        gib = 1 << 30
        logger.info("dry run: %.2f GiB per device (arguments %.2f, outputs %.2f, temp %.2f, aliased %.2f), "
                    "%.3g FLOPs per step; written to %s", sizes["total"] / gib, sizes["arguments"] / gib,
                    sizes["outputs"] / gib, sizes["temp"] / gib, sizes["aliased"] / gib, report["flops_per_step"],
                    os.path.join(workdir, DRY_RUN_FILE))
        logger.info("dry run: per device by role: %s", ", ".join(f"{k} {v / gib:.2f} GiB" for k, v in parts.items()))
        if fits is not None:
            (logger.info if fits["fits"] else logger.warning)("dry run: %s", fit_message(fits, sizes["total"]))
    return report

