"""The dry run: the tiny config's train step compiled from shapes on 8 virtual devices, no data touched."""

import json
import os

import jax
import numpy as np
import pytest

from configs import tiny
from pointvla_jax.data.processor import VLAProcessor
from pointvla_jax.data.tokenizer import build_tiny_processor_dir
from pointvla_jax.policy.batches import policy_batch
from pointvla_jax.training.dry_run import DRY_RUN_FILE, abstract_batch, config_vocab_size, dry_run

KEYS = {"devices", "global_batch", "seq_len", "params", "trainable_params", "per_device_bytes", "flops_per_step"}


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    assert jax.device_count() == 8, "conftest forces 8 host devices"
    workdir = tmp_path_factory.mktemp("dry_run")
    config = tiny.get_config()
    config.workdir = str(workdir)
    # Paths that do not exist: the dry run must not need them.
    config.data.datasets.main.path = str(workdir / "no_such_dataset")
    config.parallel.fsdp = 2
    config.freeze = "pointvla"
    return dry_run(config), workdir


def test_writes_the_design_keys_with_sane_values(report):
    result, workdir = report
    assert json.loads((workdir / DRY_RUN_FILE).read_text()) == result
    assert KEYS <= set(result)
    assert result["devices"] == 8 and result["mesh"] == {"data": 4, "fsdp": 2}
    assert result["global_batch"] == 8 and result["seq_len"] == 160
    assert 0 < result["trainable_params"] < result["params"]  # the expert is frozen but its final layer
    sizes = result["per_device_bytes"]
    assert sizes["total"] == sizes["arguments"] + sizes["outputs"] + sizes["temp"] - sizes["aliased"]
    # Arguments hold at least this device's share of params and two Adam moments (float32).
    assert sizes["arguments"] >= 3 * 4 * result["params"] / 2 * 0.9
    assert min(sizes.values()) > 0
    assert result["flops_per_step"] == pytest.approx(result["flops_per_device"] * 8)
    # At least the forward and backward matmuls of the trained parameters on every token of the batch.
    assert result["flops_per_step"] > 2 * result["trainable_params"] * result["global_batch"] * result["seq_len"]


def test_touches_no_dataset_tokenizer_or_checkpoint(report):
    _, workdir = report
    assert sorted(os.listdir(workdir)) == [DRY_RUN_FILE]


def test_abstract_batch_is_what_the_loop_feeds(tmp_path):
    config = tiny.get_config()
    config.model.expert.inject_blocks = (1,)
    config.data.point_cloud.num_points = 32
    path = tmp_path / "processor"
    build_tiny_processor_dir(path, ["lift the box", "the box is red"], vocab_size=config.processor.tiny_vocab_size)
    sizes = {camera: tuple(size) for camera, size in config.processor.camera_sizes.items()}
    processor = VLAProcessor(path, sizes, max_length=config.processor.max_length, pad_to_max_length=True)
    rows, expert = 2, config.model.expert
    rng = np.random.default_rng(0)
    raw = dict(images={camera: rng.integers(0, 255, (rows, 64, 48, 3), np.uint8) for camera in sizes},
               language_instruction=np.array([b"lift the box"] * rows), reasoning=np.array([b"the box is red", b""]),
               state=np.zeros((rows, expert.state_dim), np.float32),
               actions=np.zeros((rows, expert.horizon, expert.action_dim), np.float32),
               is_pad=np.zeros((rows, expert.horizon), bool),
               point_cloud=np.zeros((rows, 32, expert.point_dim), np.float32), point_mask=np.ones((rows, 32), bool))
    real = policy_batch(raw, processor, train=True, use_points=True)
    shapes = {k: (tuple(np.shape(v)), np.asarray(v).dtype) for k, v in real.items()}
    expected = {k: (v.shape, np.dtype(v.dtype)) for k, v in abstract_batch(config, rows, 160).items()}
    assert shapes == expected


def test_vocabulary_from_the_config():
    config = tiny.get_config()
    assert config_vocab_size(config) == config.processor.tiny_vocab_size
    config.processor.path = "/some/tokenizer"
    with pytest.raises(ValueError, match="vocab_size"):
        config_vocab_size(config)
    from configs import pointvla

    assert config_vocab_size(pointvla.get_config()) == 151936


def test_config_refuses_buckets_that_do_not_end_at_max_length():
    from configs import pointvla
    from pointvla_jax.cli.config import validate_config

    config = pointvla.get_config()
    assert config.processor.length_buckets == (128, 256, 384, 512) and config.processor.max_length == 512
    config.processor.max_length = 1024
    with pytest.raises(ValueError, match=r"processor.length_buckets \[128, 256, 384, 512\] must end at "
                                         r"processor.max_length=1024"):
        validate_config(config, "train", check_paths=False)


def test_cpu_dry_run_flags_are_added_only_where_the_user_set_none():
    from pointvla_jax.training.dry_run_flags import CPU_DRY_RUN_FLAGS, set_cpu_dry_run_flags

    environ = {"JAX_PLATFORMS": "cpu", "XLA_FLAGS": "--xla_force_host_platform_device_count=8"}
    assert set_cpu_dry_run_flags(environ) == list(CPU_DRY_RUN_FLAGS)
    assert environ["XLA_FLAGS"].split() == ["--xla_force_host_platform_device_count=8", *CPU_DRY_RUN_FLAGS]
    assert set_cpu_dry_run_flags(environ) == []  # twice: nothing more

    own = {"JAX_PLATFORMS": "cpu", "XLA_FLAGS": "--xla_backend_optimization_level=2"}
    added = set_cpu_dry_run_flags(own)
    assert "--xla_backend_optimization_level=0" not in added and len(added) == len(CPU_DRY_RUN_FLAGS) - 1
    assert own["XLA_FLAGS"].startswith("--xla_backend_optimization_level=2 ")

    accelerator = {"JAX_PLATFORMS": "cuda,cpu"}
    assert set_cpu_dry_run_flags(accelerator) == [] and "XLA_FLAGS" not in accelerator


def test_the_memory_minimising_scheduler_is_added_for_the_frozen_vlm_recipes_only():
    from configs import pointvla
    from pointvla_jax.training.dry_run_flags import (
        MEMORY_SCHEDULER_FLAG,
        prefers_memory_scheduler,
        set_cpu_dry_run_flags,
    )

    recipes = (None, "inject_only", "lora", "full")
    assert [prefers_memory_scheduler(pointvla.get_config(r)) for r in recipes] == [False, True, True, False]
    assert not prefers_memory_scheduler(tiny.get_config())
    environ = {"JAX_PLATFORMS": "cpu"}
    assert MEMORY_SCHEDULER_FLAG in set_cpu_dry_run_flags(environ, memory_scheduler=True)
    own = {"JAX_PLATFORMS": "cpu", "XLA_FLAGS": "--xla_cpu_enable_concurrency_optimized_scheduler=true"}
    assert MEMORY_SCHEDULER_FLAG not in set_cpu_dry_run_flags(own, memory_scheduler=True)
    assert MEMORY_SCHEDULER_FLAG not in set_cpu_dry_run_flags({"JAX_PLATFORMS": "cpu"})


def test_a_recipe_dry_run_with_an_absent_checkpoint_breaks_memory_down_and_says_what_to_change(tmp_path):
    """`configs/pointvla.py:CKPT,lora --config.dry_run=true` needs neither the checkpoint nor data on disk; the
    per-part breakdown adds up to XLA's total, and a device too small gets advice instead of a bare no."""
    from configs import pointvla
    from pointvla_jax.cli.config import validate_config

    config = pointvla.apply_recipe(tiny.get_config(), "lora")
    config.model.lora_rank = 2
    config.init_checkpoint = str(tmp_path / "no_such_checkpoint")
    config.data.datasets.main.path = str(tmp_path / "no_such_dataset")
    config.workdir = str(tmp_path / "run")
    config.frozen_param_dtype = "bfloat16"
    config.dry_run = True
    config.device_memory_gib = 1e-4
    validate_config(config, "train", num_devices=jax.device_count(), check_data=False)
    result = dry_run(config)
    parts, total = result["per_device_parts"], result["per_device_bytes"]["total"]
    assert set(parts) == {"frozen_params", "trainable_params", "optimizer_state", "batch", "activations_and_temp"}
    assert min(parts.values()) > 0
    # The frozen leaves are bf16 (2 bytes) and the trained ones float32 (4 bytes), each device holding all of
    # them (fsdp=1); the moments are two float32 copies of the trained ones, plus Adam's step counts.
    assert parts["frozen_params"] == 2 * (result["params"] - result["trainable_params"])
    assert parts["trainable_params"] == 4 * result["trainable_params"]
    assert 0 <= parts["optimizer_state"] - 2 * parts["trainable_params"] < 64
    assert sum(parts.values()) - parts["batch"] <= total
    fits = result["fits"]
    assert fits["device_memory_gib"] == 1e-4 and not fits["fits"]
    assert any("--config.batch_size" in line or "remat" in line for line in fits["advice"]), fits
    # The same config without the absent checkpoint is refused outside a dry run.
    config.dry_run = False
    with pytest.raises(ValueError, match="init_checkpoint"):
        validate_config(config, "train", check_data=False)
