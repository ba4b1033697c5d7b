"""train.py end to end in subprocesses: checkpoints, a stop and its resume, export, pmap, PointVLA from a 2D
export."""

import json
import os

import jax
import numpy as np
import pytest
from train_runs import run_train, subprocess_env

from pointvla_jax.data.synthetic import write_synthetic_dataset
from pointvla_jax.training.metrics_log import read_metrics

pytestmark = pytest.mark.e2e  # every case runs train.py in a subprocess

STEPS = 4


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("training")
    dataset = write_synthetic_dataset(str(root / "data"), num_episodes=8, steps=20, num_points=128)

    def train(name, *overrides, check=True, devices=1):
        result = run_train(root / name, dataset, f"--config.num_steps={STEPS}", "--config.checkpoint_every=2",
                           "--config.eval_every=4", "--config.val_batches=1", *overrides,
                           env=subprocess_env(devices))
        if check:
            assert result.returncode == 0, result.stderr[-4000:]
        return result

    # The main run stops after 2 steps (a time-sliced job) and a rerun of its command finishes it; that a resume
    # repeats the uninterrupted run's numbers exactly is test_faults' (the pmap run below agrees to rounding).
    stopped = train("full", "--config.export.every=2", "--config.stop_after_steps=2")
    interrupted = read_metrics(str(root / "full"))
    interrupted_checkpoints = sorted(os.listdir(root / "full" / "checkpoints"))
    train("full", "--config.export.every=2")
    train("pmap", "--config.parallel.mode=pmap", "--config.export.enabled=false", "--config.data.processor_workers=3",
          "--config.data.device_prefetch=1", devices=2)
    return dict(root=root, train=train, interrupted=interrupted, interrupted_checkpoints=interrupted_checkpoints,
                stopped=stopped)


def losses(records, split="train"):
    return {r["step"]: r["loss"] for r in records if r["split"] == split}


def test_run_writes_checkpoints_logs_and_export(runs):
    full = runs["root"] / "full"
    assert sorted(os.listdir(full / "checkpoints")) == ["2", "4"]
    for name in ("config.json", "dataset_statistics.json", "metrics.jsonl", "loss_curves.png"):
        assert (full / name).is_file(), name
    assert any(f.startswith("events.out.tfevents") for f in os.listdir(full / "tensorboard"))
    records = read_metrics(str(full))
    assert sorted(losses(records)) == [1, 2, 3, 4] and 4 in losses(records, "val")
    train_record = [r for r in records if r["split"] == "train"][-1]
    for key in ("loss", "action_loss", "llm_loss", "grad_norm", "learning_rate", "samples_per_second"):
        assert np.isfinite(train_record[key]), key
    assert all(0 <= r["input_wait_fraction"] <= 1 for r in records if r["split"] == "train")
    assert json.loads((full / "config.json").read_text())["num_steps"] == STEPS


def test_export_every_keeps_an_export_per_checkpoint_for_learning_curves(runs):
    from pointvla_jax.policy.export import read_export

    full = runs["root"] / "full"
    assert sorted(os.listdir(full / "exports")) == ["step_2", "step_4"]
    final, last, early = (read_export(str(d))[1] for d in (full / "export", full / "exports" / "step_4",
                                                            full / "exports" / "step_2"))
    jax.tree.map(np.testing.assert_array_equal, last, final)
    assert not all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(early), jax.tree.leaves(final)))


def test_stop_after_steps_checkpoints_and_a_rerun_finishes(runs):
    assert sorted(losses(runs["interrupted"])) == [1, 2] and runs["interrupted_checkpoints"] == ["2"]
    assert "stopped at step 2 of 4 (stop_after_steps)" in runs["stopped"].stderr
    assert sorted(losses(read_metrics(str(runs["root"] / "full")))) == [1, 2, 3, 4]  # no step repeated


def test_pmap_run_on_two_devices_matches_single_device_run(runs):
    full = read_metrics(str(runs["root"] / "full"))
    pmap = read_metrics(str(runs["root"] / "pmap"))
    np.testing.assert_allclose([r["loss"] for r in pmap], [r["loss"] for r in full], rtol=2e-5)
    assert not (runs["root"] / "pmap" / "export").exists()


def test_export_loads_and_samples_actions(runs):
    from pointvla_jax.data import synthetic
    from pointvla_jax.data.processor import VLAProcessor
    from pointvla_jax.models.pointvla import sample_actions
    from pointvla_jax.policy.batches import flatten_images
    from pointvla_jax.policy.export import read_export

    policy, params, statistics, processor_dir, _ = read_export(str(runs["root"] / "full" / "export"))
    assert "datasets" in statistics
    processor = VLAProcessor(processor_dir, {"top": (56, 56), "wrist": (28, 28)}, max_length=160)
    episode = next(synthetic.synthetic_episodes(1, steps=20, num_points=64))
    inputs = processor([{cam: episode["images"][cam][0] for cam in synthetic.CAMERAS}], [synthetic.INSTRUCTION])
    batch = dict(inputs, state=episode["state"][:1])
    out = sample_actions(policy, params, jax.random.PRNGKey(0), flatten_images(batch), reasoning=True,
                         max_new_tokens=8)
    assert out.actions.shape == (1, policy.config.expert.horizon, 14)
    assert np.isfinite(np.asarray(out.actions)).all()


def test_pointvla_from_2d_export_keeps_the_frozen_expert(runs):
    source = runs["root"] / "full" / "export"
    runs["train"]("pointvla", f"--config.init_checkpoint={source}", "--config.model.expert.inject_blocks=(1,)",
                  "--config.freeze=pointvla", "--config.stop_after_steps=0")
    from pointvla_jax.policy import load_pointvla

    _, before = load_pointvla(str(source))
    _, after = load_pointvla(str(runs["root"] / "pointvla" / "export"))
    flat_before = dict(jax.tree_util.tree_leaves_with_path(before["expert"]))
    changed = []
    for path, leaf in jax.tree_util.tree_leaves_with_path(after["expert"]):
        name = jax.tree_util.keystr(path)
        if "injector" in name:
            continue
        if name.startswith("['final_layer']"):
            changed.append(not np.array_equal(leaf, flat_before[path]))
        else:
            np.testing.assert_array_equal(leaf, flat_before[path], err_msg=name)
    assert all(changed) and changed
    adapter = after["expert"]["injector"]["blocks_1"]["adapter_out"]["kernel"]
    assert np.abs(adapter).max() > 0  # the zero-initialised adapter has learned


def test_init_checkpoint_of_another_prediction_type_is_refused(runs):
    from configs.tiny import get_config
    from pointvla_jax.training.policy_setup import initial_policy

    config = get_config()  # in process: the refusal comes before the processor or any compilation is needed
    config.init_checkpoint = str(runs["root"] / "full" / "export")
    config.model.expert.prediction_type = "sample"
    with pytest.raises(ValueError, match="expert predicts 'epsilon', config.model.expert.prediction_type is "
                                         "'sample': set --config.model.expert.prediction_type=epsilon"):
        initial_policy(config, processor=None, rng=jax.random.PRNGKey(0))


def test_unknown_config_key_is_an_error(runs):
    result = runs["train"]("bad", "--config.no_such_key=3", check=False)
    assert result.returncode != 0 and "no_such_key" in result.stderr
