"""Open-X-keyed RLDS read through a key map: values, statistics, errors, and one training step via train.py."""

import os
import subprocess
import sys

import ml_collections
import numpy as np
import pytest
from command_helpers import xla_flags
from data_helpers import OPENX_KEY_MAP, write_openx_dataset
from train_runs import SMALL_MODEL

from pointvla_jax.data import pipeline
from pointvla_jax.data.key_map import resolve_keys
from pointvla_jax.data.normalization import unnormalize
from pointvla_jax.data.paths import open_dataset

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def openx(tmp_path_factory):
    root = tmp_path_factory.mktemp("openx")
    directory, episodes = write_openx_dataset(str(root / "rlds"))
    return dict(root=root, dir=directory, episodes=episodes)


def mapped_config(path, key_map=OPENX_KEY_MAP, **point_overrides):
    config = pipeline.get_data_config()
    config.datasets.main.path = path
    config.datasets.main.key_map.update(ml_collections.ConfigDict(key_map))
    config.cameras = ("top", "wrist")
    config.image_size = ()  # the stored sizes: the images must come back bit for bit
    config.chunk_size = 4
    config.batch_size = 4
    config.val_fraction = 0.0
    config.point_cloud.num_points = 64
    config.point_cloud.crop_low, config.point_cloud.crop_high = (-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)
    return config


def test_mapped_dataset_reads_the_mapped_values(openx, tmp_path):
    config = mapped_config(openx["dir"])
    statistics = pipeline.load_or_compute_statistics(config, str(tmp_path))
    stats = statistics["datasets"]["main"]
    all_states = np.concatenate([e["proprio"] for e in openx["episodes"]])
    np.testing.assert_allclose(stats["state"]["mean"], all_states.mean(0), rtol=1e-5, atol=1e-6)
    assert stats["num_steps"] == len(all_states)
    seen = 0
    for batch in pipeline.numpy_batches(pipeline.make_dataset(config, "all", statistics, 0, 1)):
        for i, t in enumerate(batch["step_index"]):
            # "all" reads episodes in order: find this sample's by the instruction.
            episode = openx["episodes"][int(batch["language_instruction"][i].split()[-1])]
            np.testing.assert_array_equal(batch["images"]["top"][i], episode["image"][t])
            np.testing.assert_array_equal(batch["images"]["wrist"][i], episode["wrist_image"][t])
            np.testing.assert_allclose(unnormalize(batch["state"][i], stats["state"], "mean_std"),
                                       episode["proprio"][t], rtol=1e-5, atol=1e-5)
            np.testing.assert_allclose(unnormalize(batch["actions"][i, 0], stats["action"], "min_max"),
                                       episode["action"][t], rtol=1e-5, atol=1e-5)
            assert batch["point_cloud_valid"][i] and batch["point_mask"][i].all()
            # Every point is inside the box and kept: the sampled set is the stored one, reordered.
            np.testing.assert_allclose(np.sort(batch["point_cloud"][i], axis=0), np.sort(episode["points"][t], axis=0))
            assert batch["reasoning"][i] == "" and batch["file_path"][i] == ""
            seen += 1
    assert seen == sum(len(e["proprio"]) for e in openx["episodes"])


@pytest.mark.parametrize("field, value, message", [
    ("state", "qpos", "key_map.state = 'qpos' is not a key of the dataset's observation; it has ['image', 'points', "
                      "'proprio', 'wrist_image']"),
    ("language", "language_instruction", "key_map.language = 'language_instruction' is not a key of the dataset's "
                                         "steps; it has ['action', 'is_first'"),
    ("images", {"top": "rgb"}, "key_map.images.top = 'rgb' is not a key"),
    ("point_cloud", "proprio", "key_map.point_cloud = 'proprio' must name a float (N, 3|6) feature"),
    ("action", "is_first", "key_map.action = 'is_first' must name a vector feature"),
])
def test_a_mapped_key_the_dataset_lacks_is_named(openx, field, value, message):
    key_map = dict(OPENX_KEY_MAP, **{field: value})
    with pytest.raises(ValueError) as error:
        resolve_keys(open_dataset(openx["dir"]).info, key_map, "dataset main")
    assert message in str(error.value)


def test_unmapped_foreign_dataset_and_bad_key_map_fields_are_errors(openx, tmp_path):
    with pytest.raises(ValueError, match=r"no `image_<camera>` observation keys; name the cameras with key_map.images"):
        resolve_keys(open_dataset(openx["dir"]).info, None)
    config = mapped_config(openx["dir"])
    config.datasets.main.key_map.proprio = "x"
    with pytest.raises(ValueError, match=r"config.datasets.main.key_map: unknown fields \['proprio'\]"):
        pipeline.validate_data_config(config)


def test_own_schema_needs_no_key_map(data_root):
    keys = resolve_keys(open_dataset(data_root["pc"]["dir"]).info)
    assert keys.cameras == ("top", "wrist") and keys.state == "state" and keys.point_cloud == "point_cloud"
    assert keys.reasoning == "reasoning" and keys.point_dim == 6


@pytest.mark.e2e
def test_one_training_step_on_the_openx_dataset_with_the_key_map_from_the_command_line(openx):
    workdir = openx["root"] / "train"
    images = repr(dict(OPENX_KEY_MAP["images"]))
    key_map = [f"--config.data.datasets.main.key_map.images={images}"] + [
        f"--config.data.datasets.main.key_map.{field}={OPENX_KEY_MAP[field]}"
        for field in ("state", "action", "language", "point_cloud")]
    args = [sys.executable, os.path.join(REPO, "train.py"), "--config", os.path.join(REPO, "configs", "tiny.py"),
            f"--config.workdir={workdir}", f"--config.data.datasets.main.path={openx['dir']}", *key_map,
            "--config.num_steps=1", "--config.batch_size=2", "--config.eval_every=0", "--config.log_every=1",
            "--config.checkpoint_every=1", "--config.export.enabled=false", "--config.data.point_cloud.num_points=32",
            *SMALL_MODEL, "--config.model.expert.inject_blocks=(1,)"]  # the points into the smaller expert
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": xla_flags()}
    result = subprocess.run(args, capture_output=True, text=True, env=env, cwd=REPO, timeout=900)
    assert result.returncode == 0, result.stderr[-4000:]
    from pointvla_jax.training.metrics_log import read_metrics

    records = [r for r in read_metrics(str(workdir)) if r["split"] == "train"]
    assert [r["step"] for r in records] == [1] and np.isfinite(records[0]["loss"])
