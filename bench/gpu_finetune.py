"""Benchmark on one accelerator: a few real train steps of a configs/pointvla.py recipe at paper size.

    python bench/gpu_finetune.py --config configs/pointvla.py:inject_only --config.batch_size=8 \
        --config.processor.max_length=384 --config.processor.length_buckets="(128,256,384)" --steps 5

    # the CPU dry run's prediction beside the measurement:
    python bench/gpu_finetune.py --config configs/pointvla.py:lora ... --predicted /tmp/size_lora/dry_run.json

What runs is the training loop's own step (`JitPlacement.train_step` over a one-device mesh, the freeze
labels, `frozen_param_dtype` and LoRA of the config) on random weights of the config's shapes and on a
synthetic batch laid out as the processor lays out a DexVLA sample: per camera <|vision_start|>, its image
tokens and <|vision_end|>, then text up to `processor.max_length` (every position valid: the longest bucket,
full), the last 32 positions labelled as the reasoning answer. No checkpoint, dataset or tokenizer is read.
The weights are drawn leaf by leaf (normal, std 0.02) straight into their dtypes and the moments start at
zero, so no float32 copy of the frozen weights exists at any time and the device's peak memory is the
step's own.

Reported (printed, and written as JSON to --out): the card (`device_kind`), the compile time, XLA's memory
analysis of this compile per part (the dry run's numbers on this device) and, with --predicted, the CPU dry
run's total beside them; the measured peak (`memory_stats()["peak_bytes_in_use"]`); the median step time
over --steps after --warmup steps, samples/s, XLA's FLOPs per step and the MFU against the card's dense
bfloat16 peak (PEAK_BF16_TFLOPS by device name, or --peak_tflops).
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags
from ml_collections import config_flags

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)  # configs/ and pointvla_jax/ of this checkout
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from machine import describe_machine  # noqa: E402

_CONFIG = config_flags.DEFINE_config_file("config", os.path.join(REPO, "configs/pointvla.py:inject_only"),
                                          "A configs/pointvla.py recipe (overrides with --config.KEY=VALUE).")
_STEPS = flags.DEFINE_integer("steps", 5, "Timed steps (after the warm-up).")
_WARMUP = flags.DEFINE_integer("warmup", 2, "Untimed steps first (the first one runs the compiled program cold).")
_OUT = flags.DEFINE_string("out", "bench/results/gpu_finetune.json", "Where the JSON goes.")
_PREDICTED = flags.DEFINE_string("predicted", "", "A dry_run.json of the same config (e.g. the CPU dry run's).")
_PEAK = flags.DEFINE_float("peak_tflops", 0.0, "The card's dense bf16 peak in TFLOP/s (default: by device name).")

GIB = 1 << 30
ANSWER_TOKENS = 32  # labelled positions at the end of each row: a reasoning answer's length
# Dense (no sparsity) bfloat16 tensor-core peaks from the vendors' data sheets, TFLOP/s; the first name
# contained in `device_kind` wins, so the more specific names come first.
PEAK_BF16_TFLOPS = (("H100 PCIe", 756.0), ("H100 NVL", 835.0), ("H100", 989.4), ("H200", 989.4),
                    ("GH200", 989.4), ("A100", 312.0), ("L40S", 362.0), ("RTX 4090", 165.2), ("L4", 121.0))


def peak_tflops(device_kind: str, override: float) -> float:
    """The card's dense bf16 peak (0: unknown, no MFU reported)."""
    if override:
        return override
    return next((tflops for name, tflops in PEAK_BF16_TFLOPS if name in device_kind), 0.0)


def synthetic_batch(config, vlm_config, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """A full-length batch with `abstract_batch`'s shapes and dtypes and real token structure (module docstring)."""
    from pointvla_jax.models.tokens import IGNORE_INDEX
    from pointvla_jax.training.dry_run import abstract_batch, image_patches

    batch_size, seq_len = config.batch_size, config.processor.max_length
    shapes = abstract_batch(config, batch_size, seq_len)
    merge = vlm_config.vision_config.spatial_merge_size
    prompt = []
    for t, h, w in image_patches(config):
        prompt += [vlm_config.vision_start_token_id] + [vlm_config.image_token_id] * (t * h * w // merge**2) \
            + [vlm_config.vision_end_token_id]
    if len(prompt) + ANSWER_TOKENS > seq_len:
        raise ValueError(f"processor.max_length={seq_len} is shorter than the {len(prompt)} image tokens and "
                         f"the {ANSWER_TOKENS}-token answer")
    from pointvla_jax.data.tokenizer import SPECIAL_TOKENS
    from pointvla_jax.training.dry_run import ConfigVocabulary

    vocab = ConfigVocabulary(vlm_config.text_config.vocab_size)
    special = [vocab.convert_tokens_to_ids(token) for token in SPECIAL_TOKENS]
    ordinary = np.setdiff1d(np.arange(vocab.size), special)  # text tokens: no image, pad or end marker among them
    text = rng.choice(ordinary, (batch_size, seq_len - len(prompt)))
    ids = np.concatenate([np.tile(np.asarray(prompt), (batch_size, 1)), text], axis=1).astype(np.int32)
    labels = np.full_like(ids, IGNORE_INDEX)
    labels[:, -ANSWER_TOKENS:] = ids[:, -ANSWER_TOKENS:]
    grids = np.asarray(image_patches(config), np.int32)
    batch = dict(input_ids=ids, attention_mask=np.ones_like(ids), labels=labels,
                 image_grid_thw=np.tile(grids[None], (batch_size, 1, 1)),
                 pixel_values=rng.standard_normal(shapes["pixel_values"].shape, np.float32),
                 state=rng.standard_normal(shapes["state"].shape, np.float32),
                 actions=rng.uniform(-1, 1, shapes["actions"].shape).astype(np.float32),
                 is_pad=np.zeros(shapes["is_pad"].shape, bool))
    if "points" in shapes:
        batch.update(points=rng.uniform(-1, 1, shapes["points"].shape).astype(np.float32),
                     points_mask=np.ones(shapes["points_mask"].shape, bool))
    for key, spec in shapes.items():
        assert batch[key].shape == spec.shape and batch[key].dtype == spec.dtype, (key, batch[key].shape, spec)
    return batch


def random_state(abstract_state, seed: int):
    """The train state of `abstract_state` (ShapeDtypeStructs with shardings): params normal(0, 0.02) drawn
    leaf by leaf in their own dtypes, everything else zero (moments, step) and the rng key from `seed`."""
    keys = iter(jax.random.split(jax.random.PRNGKey(seed), len(jax.tree_util.tree_leaves(abstract_state.params))))

    def draw(leaf):
        if not jnp.issubdtype(leaf.dtype, jnp.floating):
            return jnp.zeros(leaf.shape, leaf.dtype, device=leaf.sharding)
        make = jax.jit(lambda key: (0.02 * jax.random.normal(key, leaf.shape, jnp.float32)).astype(leaf.dtype),
                       out_shardings=leaf.sharding)
        return make(next(keys))

    zeros = lambda leaf: jnp.zeros(leaf.shape, leaf.dtype, device=leaf.sharding)  # noqa: E731
    return abstract_state._replace(
        step=zeros(abstract_state.step), params=jax.tree_util.tree_map(draw, abstract_state.params),
        opt_state=jax.tree_util.tree_map(zeros, abstract_state.opt_state),
        rng=jax.device_put(jax.random.PRNGKey(seed), abstract_state.rng.sharding))


def main(argv):
    del argv
    from pointvla_jax.models.pointvla import PointVLA, pointvla_loss_terms
    from pointvla_jax.models.sampling import expert_scheduler
    from pointvla_jax.policy.batches import flatten_images
    from pointvla_jax.training import sharding
    from pointvla_jax.training.dry_run import (
        ConfigProcessor,
        ConfigVocabulary,
        config_vocab_size,
        fit_report,
        memory_parts,
    )
    from pointvla_jax.training.initial_state import random_params, training_setup
    from pointvla_jax.training.optimizer import count_parameters
    from pointvla_jax.training.parallel import JitPlacement
    from pointvla_jax.training.policy_setup import policy_config

    config = _CONFIG.value
    device = jax.devices()[0]
    kind = device.device_kind
    policy_cfg = policy_config(config, ConfigProcessor(ConfigVocabulary(config_vocab_size(config))))
    model = PointVLA(policy_cfg)
    setup = training_setup(config, model, random_params(policy_cfg, jax.random.PRNGKey(config.seed)))
    counts = count_parameters(setup.abstract_params, setup.labels)
    scheduler = expert_scheduler(policy_cfg.expert)
    loss_fn = lambda p, b, keys: pointvla_loss_terms(model, p, flatten_images(b), keys, scheduler)  # noqa: E731
    placement = JitPlacement(sharding.make_mesh(devices=[device]), setup.abstract_state)
    step = placement.train_step(loss_fn, setup.optimizer, setup.labels, setup.schedule,
                                config.parallel.grad_accum_steps)
    host_batch = synthetic_batch(config, policy_cfg.vlm, np.random.default_rng(config.seed))
    batch = placement.put_batch(host_batch)
    abstract_state = placement.abstract_state(setup.abstract_state)

    start = time.perf_counter()
    compiled = step.lower(abstract_state, batch).compile()
    compile_s = time.perf_counter() - start
    memory = compiled.memory_analysis()
    sizes = dict(arguments=int(memory.argument_size_in_bytes), outputs=int(memory.output_size_in_bytes),
                 temp=int(memory.temp_size_in_bytes), aliased=int(memory.alias_size_in_bytes))
    sizes["total"] = sizes["arguments"] + sizes["outputs"] + sizes["temp"] - sizes["aliased"]
    batch_specs = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), batch)
    parts = memory_parts(abstract_state, setup.labels, batch_specs, sizes["temp"])
    costs = compiled.cost_analysis()
    costs = costs[0] if isinstance(costs, list | tuple) else costs
    flops = float((costs or {}).get("flops", 0.0))

    state = random_state(abstract_state, config.seed)
    jax.block_until_ready(state)
    stats = device.memory_stats() or {}
    state_bytes = int(stats.get("bytes_in_use", 0))
    times, losses = [], []
    for i in range(_WARMUP.value + _STEPS.value):
        start = time.perf_counter()
        state, metrics = compiled(state, batch)
        loss = float(jax.device_get(metrics["loss"]))  # waits for the step
        if i >= _WARMUP.value:
            times.append(time.perf_counter() - start)
            losses.append(loss)
    stats = device.memory_stats() or {}
    step_s = statistics.median(times)
    peak = peak_tflops(kind, _PEAK.value)
    result = dict(device_kind=kind, platform=device.platform, machine=describe_machine(),
                  freeze=str(config.freeze),
                  lora_rank=policy_cfg.lora_rank, remat=policy_cfg.remat, batch_size=config.batch_size,
                  seq_len=config.processor.max_length, params=counts["total"], trainable_params=counts["trainable"],
                  compile_seconds=round(compile_s, 1), predicted_bytes=sizes, predicted_parts=parts,
                  state_bytes_in_use=state_bytes, peak_bytes_in_use=int(stats.get("peak_bytes_in_use", 0)),
                  bytes_limit=int(stats.get("bytes_limit", 0)), step_seconds=step_s,
                  step_seconds_all=times, samples_per_second=config.batch_size / step_s,
                  xla_flops_per_step=flops, peak_bf16_tflops=peak,
                  mfu=flops / step_s / (peak * 1e12) if peak else None, losses=losses)
    fits = fit_report(config, parts, sizes["total"], 1)
    if fits is not None:
        result["fits"] = fits
    if _PREDICTED.value:
        with open(_PREDICTED.value) as f:
            dry = json.load(f)
        result["dry_run"] = dict(path=_PREDICTED.value, per_device_bytes=dry["per_device_bytes"],
                                 per_device_parts=dry.get("per_device_parts"), platform=dry.get("platform"),
                                 flops_per_device=dry.get("flops_per_device"))

    print(f"card: {kind} ({device.platform}); {counts['total'] / 1e6:.1f} M params, "
          f"{counts['trainable'] / 1e6:.1f} M trained; batch {config.batch_size}, sequence "
          f"{config.processor.max_length}, remat {policy_cfg.remat}, lora rank {policy_cfg.lora_rank}")
    print(f"compile {compile_s:.1f} s; XLA's plan on this card: {sizes['total'] / GIB:.2f} GiB ("
          + ", ".join(f"{k} {v / GIB:.2f}" for k, v in parts.items()) + ")")
    if "dry_run" in result:
        dry_total = result["dry_run"]["per_device_bytes"]["total"]
        print(f"dry run ({result['dry_run']['platform']}): {dry_total / GIB:.2f} GiB")
    print(f"measured peak {result['peak_bytes_in_use'] / GIB:.2f} GiB (state alone {state_bytes / GIB:.2f} GiB; "
          f"allocator limit {result['bytes_limit'] / GIB:.2f} GiB)")
    mfu = f"{result['mfu']:.1%}" if result["mfu"] is not None else "n/a (unknown card: --peak_tflops)"
    print(f"step {step_s * 1e3:.1f} ms (median of {len(times)}), {result['samples_per_second']:.2f} samples/s, "
          f"{flops / 1e12:.1f} TFLOP per step, MFU {mfu}; losses {[round(x, 4) for x in losses]}")
    os.makedirs(os.path.dirname(os.path.abspath(_OUT.value)), exist_ok=True)
    with open(_OUT.value, "w") as f:
        json.dump(result, f, indent=1)
    print(f"written to {_OUT.value}")


if __name__ == "__main__":
    app.run(main)
