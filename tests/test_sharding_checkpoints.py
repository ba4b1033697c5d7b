"""Mesh/sharding rules on 8 CPU devices, orbax checkpoints that restore exactly, and what a workdir accepts."""

import json
import os
import signal

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest
from jax.sharding import PartitionSpec

from pointvla_jax.training.checkpoints import Checkpointer, CheckpointMismatchError, PreemptionGuard, abstract_like
from pointvla_jax.training.metrics_log import truncate_metrics
from pointvla_jax.training.sharding import (
    FSDP_AXIS,
    batch_sharding,
    check_global_batch,
    leaf_spec,
    make_mesh,
    shard_batch,
    state_shardings,
)
from pointvla_jax.training.workdir import (
    WorkdirMismatchError,
    config_differences,
    fixed_differences,
    prepare_workdir,
    record_config,
)


def test_mesh_shapes():
    assert jax.device_count() == 8
    assert dict(make_mesh().shape) == {"data": 8, "fsdp": 1}
    assert dict(make_mesh(fsdp=4).shape) == {"data": 2, "fsdp": 4}
    with pytest.raises(ValueError, match="does not divide"):
        make_mesh(fsdp=3)


def test_leaf_spec_shards_largest_divisible_axis():
    assert leaf_spec((1024, 4096), 4) == PartitionSpec(None, FSDP_AXIS)
    assert leaf_spec((4096, 1030), 4) == PartitionSpec(FSDP_AXIS, None)
    assert leaf_spec((1030, 1030), 4) == PartitionSpec()  # indivisible
    assert leaf_spec((16,), 4) == PartitionSpec()          # small
    assert leaf_spec((1024, 4096), 1) == PartitionSpec()


def test_fsdp_state_and_batch_placement():
    mesh = make_mesh(fsdp=4)
    params = {"big": jnp.ones((512, 1024)), "small": jnp.ones((3,))}
    shardings = state_shardings(params, mesh)
    placed = jax.device_put(params, shardings)
    assert placed["big"].addressable_shards[0].data.shape == (512, 256)
    assert placed["small"].sharding.is_fully_replicated
    batch = shard_batch({"x": np.arange(16 * 3, dtype=np.float32).reshape(16, 3)}, mesh)
    assert batch["x"].sharding == batch_sharding(mesh)
    np.testing.assert_array_equal(np.asarray(batch["x"]), np.arange(48).reshape(16, 3))
    with pytest.raises(ValueError, match="does not split over 8 devices"):
        shard_batch({"x": np.zeros((12, 3))}, mesh)
    with pytest.raises(ValueError, match="not divisible by the 8 devices"):
        check_global_batch(12, mesh)
    with pytest.raises(ValueError, match=r"x config.parallel.grad_accum_steps=2 = 16; use a multiple of 16"):
        check_global_batch(8, mesh, grad_accum_steps=2)


def test_checkpoint_round_trip_and_retention(tmp_path):
    state = {"params": {"w": jnp.arange(6.0).reshape(2, 3)}, "step": jnp.int32(0),
             "rng": jax.random.key_data(jax.random.PRNGKey(3))}
    checkpointer = Checkpointer(str(tmp_path), save_every=2, max_to_keep=2)
    for step in range(1, 7):
        state = jax.tree_util.tree_map(lambda x: x + 1, state)
        checkpointer.save(step, state, {"batches_consumed": step * 10})
    checkpointer.wait()
    assert checkpointer.all_steps() == [4, 6]
    restored, meta = checkpointer.restore(abstract_like(state))
    jax.tree_util.tree_map(np.testing.assert_array_equal, restored, state)
    assert meta == {"batches_consumed": 60}
    path = checkpointer.write_json("dataset_statistics.json", {"action": {"mean": [0.0]}})
    assert os.path.isfile(path)
    checkpointer.close()
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        Checkpointer(str(tmp_path / "empty"), save_every=1).restore(abstract_like(state))


def test_preemption_guard_catches_sigterm():
    with PreemptionGuard() as guard:
        assert not guard.should_stop(0)
        os.kill(os.getpid(), signal.SIGTERM)
        assert guard.should_stop(1)


def test_restore_of_another_shape_names_the_parameter_and_both_shapes(tmp_path):
    checkpointer = Checkpointer(str(tmp_path), save_every=1, async_save=False)
    checkpointer.save(1, {"params": {"w": jnp.zeros((2, 3)), "b": jnp.zeros((3,))}}, {"step": 1})
    checkpointer.wait()
    other = {"params": {"w": jax.ShapeDtypeStruct((4, 3), jnp.float32), "b": jax.ShapeDtypeStruct((3,), jnp.float32),
                        "extra": jax.ShapeDtypeStruct((1,), jnp.float32)}}
    with pytest.raises(CheckpointMismatchError) as error:
        checkpointer.restore(other)
    message = str(error.value)
    assert "params/w: checkpoint (2, 3), this run (4, 3)" in message
    assert "params/extra: only in this run" in message and "params/b" not in message
    assert "strict" not in message
    checkpointer.close()


def tiny_run_config(workdir, **changes):
    config = ml_collections.ConfigDict(dict(
        workdir=str(workdir), num_steps=3, log_every=1, seed=0,
        model=dict(expert=dict(num_heads=4, width=64)),
        data=dict(datasets=dict(main=dict(path="/data/a/1.0.0")), num_threads=2),
        optimizer=dict(learning_rate=1e-3, warmup_steps=0)))
    for key, value in changes.items():
        node = config
        *parents, leaf = key.split(".")
        for parent in parents:
            node = node[parent]
        node[leaf] = value
    return config


def test_resume_refuses_another_architecture_or_dataset_and_allows_run_keys(tmp_path):
    assert not prepare_workdir(str(tmp_path), tiny_run_config(tmp_path))
    assert not (tmp_path / "config.json").exists()  # recorded once the run's checks pass (record_config)
    record_config(str(tmp_path), tiny_run_config(tmp_path))
    (tmp_path / "checkpoints" / "3").mkdir(parents=True)
    # configs/pointvla.py derives the warm-up from num_steps: an extended run changes both.
    extended = tiny_run_config(tmp_path, num_steps=5, log_every=2, **{"data.num_threads": 4,
                                                                      "optimizer.warmup_steps": 1})
    assert prepare_workdir(str(tmp_path), extended)
    assert json.loads((tmp_path / "config.json").read_text())["num_steps"] == 3  # checked, not yet recorded
    record_config(str(tmp_path), extended)
    changed = tiny_run_config(tmp_path, **{"model.expert.num_heads": 2, "data.datasets.main.path": "/data/b/1.0.0"})
    with pytest.raises(WorkdirMismatchError) as error:
        prepare_workdir(str(tmp_path), changed)
    message = str(error.value)
    assert "model.expert.num_heads: 4 → 2" in message
    assert "data.datasets.main.path: '/data/a/1.0.0' → '/data/b/1.0.0'" in message
    assert "--config.workdir=" in message
    assert json.loads((tmp_path / "config.json").read_text())["num_steps"] == 5  # not overwritten by the refused run
    with pytest.raises(WorkdirMismatchError, match="checkpoint at step 3, past num_steps=2"):
        prepare_workdir(str(tmp_path), tiny_run_config(tmp_path, num_steps=2))
    assert json.loads((tmp_path / "config.json").read_text())["num_steps"] == 5


def test_a_workdir_without_checkpoint_starts_afresh_on_a_new_dataset(tmp_path):
    record_config(str(tmp_path), tiny_run_config(tmp_path))
    (tmp_path / "dataset_statistics.json").write_text("{}")
    (tmp_path / "processor").mkdir()
    new = tiny_run_config(tmp_path, **{"data.datasets.main.path": "/data/b/1.0.0"})
    prepare_workdir(str(tmp_path), new)
    record_config(str(tmp_path), new)
    assert not (tmp_path / "dataset_statistics.json").exists() and not (tmp_path / "processor").exists()
    assert json.loads((tmp_path / "config.json").read_text())["data"]["datasets"]["main"]["path"] == "/data/b/1.0.0"


def test_config_differences_name_added_and_removed_keys():
    differences = config_differences({"a": {"b": 1, "c": 2}}, {"a": {"b": 1, "d": 3}})
    assert differences == [("a.c", 2, "<absent>"), ("a.d", "<absent>", 3)]


def test_a_run_recorded_before_frame_stride_resumes_at_its_default_only():
    old = {"data": {"chunk_size": 50}}
    assert fixed_differences(old, {"data": {"chunk_size": 50, "frame_stride": 1, "processor_workers": 4}}) == []
    assert fixed_differences(old, {"data": {"chunk_size": 50, "frame_stride": 2}}) == [
        ("data.frame_stride", "<absent>", 2)]


def test_truncate_metrics_drops_records_past_the_restored_step(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text("".join(json.dumps({"step": s, "split": "train", "loss": 1.0}) + "\n" for s in (1, 2, 3, 4)))
    truncate_metrics(str(path), 2)
    assert [json.loads(line)["step"] for line in path.read_text().splitlines()] == [1, 2]
