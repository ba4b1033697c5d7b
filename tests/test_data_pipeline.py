"""RLDS → batches: round trip, chunks and is_pad, determinism, splits, hosts, mixtures, errors."""

import itertools
import json

import ml_collections
import numpy as np
import pytest
from data_helpers import ACTION_DIM, IMAGE_SIZE, LENGTHS, STATE_DIM

from pointvla_jax.data import pipeline
from pointvla_jax.data.normalization import STATISTICS_FILE, unnormalize

CHUNK = 50


def small_config(paths: dict, **overrides):
    config = pipeline.get_data_config()
    config.datasets = {name: {"path": path, "weight": 1.0} for name, path in paths.items()}
    config.image_size = IMAGE_SIZE
    config.chunk_size = CHUNK
    config.batch_size = 4
    config.shuffle_buffer_size = 16
    config.point_cloud.num_points = 16
    config.point_cloud.crop_low = (-1.0, -1.0, -1.0)
    config.point_cloud.crop_high = (1.0, 1.0, 1.0)
    for key, value in overrides.items():
        set_key(config, key, value)
    return config


def set_key(config, dotted_key: str, value):
    """config["a.b.c"] = value, adding the key if it is new (to test unknown keys)."""
    *parents, leaf = dotted_key.split(".")
    for parent in parents:
        config = config[parent]
    with config.unlocked():
        config[leaf] = value


@pytest.fixture(scope="module")
def pc_setup(data_root, tmp_path_factory):
    config = small_config({"pc": data_root["pc"]["dir"]})
    workdir = str(tmp_path_factory.mktemp("work"))
    statistics = pipeline.load_or_compute_statistics(config, workdir)
    return config, statistics, workdir


def all_samples(config, statistics, split="all", process_index=0, process_count=1):
    """Every sample of a one-pass split, as a list of per-sample dicts."""
    samples = []
    dataset = pipeline.make_dataset(config, split, statistics, process_index, process_count)
    for batch in pipeline.numpy_batches(dataset):
        for i in range(len(batch["step_index"])):
            samples.append(
                {k: ({c: v[c][i] for c in v} if isinstance(v, dict) else v[i]) for k, v in batch.items()}
            )
    return samples


def check_frame_and_chunk(sample: dict, source: dict, stats: dict) -> int:
    """Asserts a sample is its source episode's step t (state, images, texts) with the chunk
    action[t : t + CHUNK] (the last action repeated past the end, is_pad there); returns t."""
    t, length = int(sample["step_index"]), len(source["state"])
    np.testing.assert_allclose(
        unnormalize(sample["state"], stats["state"], "mean_std"), source["state"][t], rtol=1e-5, atol=1e-5
    )
    expected_pad = np.arange(t, t + CHUNK) >= length
    np.testing.assert_array_equal(sample["is_pad"], expected_pad)
    actions = unnormalize(sample["actions"], stats["action"], "min_max")
    valid = min(CHUNK, length - t)
    np.testing.assert_allclose(actions[:valid], source["action"][t : t + valid], rtol=1e-5, atol=1e-5)
    # Past the end the last action repeats (and is_pad masks it).
    np.testing.assert_allclose(actions[valid:], np.broadcast_to(source["action"][-1], actions[valid:].shape),
                               rtol=1e-5, atol=1e-5)
    for cam in ("top", "wrist"):
        np.testing.assert_array_equal(sample["images"][cam], source["images"][cam][t])
    assert sample["language_instruction"] == source["language_instruction"]
    assert sample["reasoning"] == source["reasoning"][t]
    return t


def test_round_trip_values_chunks_and_padding(pc_setup, data_root):
    config, statistics, _ = pc_setup
    stats = statistics["datasets"]["pc"]
    sources = data_root["pc"]["episodes"]
    samples = all_samples(config, statistics)
    assert len(samples) == sum(LENGTHS)
    seen = set()
    for sample in samples:
        source = sources[sample["file_path"]]
        t = check_frame_and_chunk(sample, source, stats)
        seen.add((sample["file_path"], t))
        # 20 + t points all inside the box; 16 drawn without repeats, colours dropped.
        original = {tuple(p) for p in source["point_cloud"][t][:, :3]}
        assert sample["point_cloud"].shape == (16, 3) and sample["point_cloud_valid"] and sample["point_mask"].all()
        assert all(tuple(p) in original for p in sample["point_cloud"])
        assert len({tuple(p) for p in sample["point_cloud"]}) == 16
    assert len(seen) == sum(LENGTHS)


def test_frame_stride_keeps_every_kth_frame_with_full_rate_chunks(pc_setup, data_root):
    config, statistics, _ = pc_setup
    stride = 3
    strided = small_config({"pc": config.datasets.pc.path}, frame_stride=stride)
    sources = data_root["pc"]["episodes"]
    val_files = {s["file_path"] for s in all_samples(strided, statistics, split="val")}
    expected = {(f, t) for f, source in sources.items() if f not in val_files
                for t in range(0, len(source["state"]), stride)}
    batches = pipeline.numpy_batches(pipeline.make_dataset(strided, "train", statistics, 0, 1))
    seen = []
    for batch in itertools.islice(batches, 3 * len(expected) // strided.batch_size):  # ~3 epochs
        for i in range(len(batch["step_index"])):
            sample = {k: ({c: v[c][i] for c in v} if isinstance(v, dict) else v[i]) for k, v in batch.items()}
            seen.append((sample["file_path"], check_frame_and_chunk(sample, sources[sample["file_path"]],
                                                                    statistics["datasets"]["pc"])))
    assert set(seen) == expected  # exactly the kept frames, each of them, and no other
    # Validation is not subsampled: every step of the held-out episodes.
    val_steps = sum(len(sources[f]["state"]) for f in val_files)
    assert len(all_samples(strided, statistics, split="val")) == val_steps


def test_episode_shorter_than_chunk_pads_exactly(pc_setup):
    config, statistics, _ = pc_setup
    samples = [s for s in all_samples(config, statistics) if s["file_path"] == "pc_0"]  # 3 steps
    assert [int(s["step_index"]) for s in samples] == [0, 1, 2]
    assert [int((~s["is_pad"]).sum()) for s in samples] == [3, 2, 1]


def test_batch_shapes_and_dtypes(pc_setup):
    config, statistics, _ = pc_setup
    config = small_config({"pc": config.datasets.pc.path}, image_size=(6, 6), **{"point_cloud.point_dim": 6})
    batch = next(pipeline.numpy_batches(pipeline.make_dataset(config, "train", statistics, 0, 1)))
    assert batch["images"]["top"].shape == (4, 6, 6, 3) and batch["images"]["top"].dtype == np.uint8
    assert batch["state"].shape == (4, STATE_DIM) and batch["state"].dtype == np.float32
    assert batch["actions"].shape == (4, CHUNK, ACTION_DIM) and batch["actions"].dtype == np.float32
    assert batch["is_pad"].shape == (4, CHUNK) and batch["is_pad"].dtype == bool
    assert batch["point_cloud"].shape == (4, 16, 6)
    assert batch["point_mask"].shape == (4, 16) and batch["point_mask"].dtype == bool
    assert batch["point_cloud_valid"].all()
    assert isinstance(batch["language_instruction"][0], str)


def _first_batches(config, statistics, count=3):
    batches = pipeline.numpy_batches(pipeline.make_dataset(config, "train", statistics, 0, 1))
    return list(itertools.islice(batches, count))


def test_training_stream_is_deterministic_given_the_seed(pc_setup):
    config, statistics, _ = pc_setup
    a, b = _first_batches(config, statistics), _first_batches(config, statistics)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x["actions"], y["actions"])
        np.testing.assert_array_equal(x["point_cloud"], y["point_cloud"])
        np.testing.assert_array_equal(x["images"]["top"], y["images"]["top"])
    other = _first_batches(small_config({"pc": config.datasets.pc.path}, seed=1), statistics)
    assert not all(np.array_equal(x["actions"], y["actions"]) for x, y in zip(a, other))


def test_train_and_val_split_by_episode(pc_setup):
    config, statistics, _ = pc_setup
    config = small_config({"pc": config.datasets.pc.path}, val_fraction=0.25)
    val = {s["file_path"] for s in all_samples(config, statistics, split="val")}
    train = set()
    for batch in itertools.islice(pipeline.numpy_batches(pipeline.make_dataset(config, "train", statistics, 0, 1)), 40):
        train |= set(batch["file_path"])
    assert len(val) == 1 and len(train) == 3 and not (val & train)


def test_hosts_read_disjoint_episodes(pc_setup):
    config, statistics, _ = pc_setup
    per_host = [
        {s["file_path"] for s in all_samples(config, statistics, process_index=i, process_count=2)}
        for i in range(2)
    ]
    assert per_host[0].isdisjoint(per_host[1])
    assert per_host[0] | per_host[1] == {f"pc_{i}" for i in range(len(LENGTHS))}
    # Without explicit indices the host comes from JAX (one process here).
    batches = pipeline.numpy_batches(pipeline.make_dataset(config, "all", statistics))
    assert sum(len(b["step_index"]) for b in batches) == sum(LENGTHS)


def test_farthest_point_sampling_and_crop_box(pc_setup):
    config, statistics, _ = pc_setup
    config = small_config(
        {"pc": config.datasets.pc.path},
        **{"point_cloud.sampling": "farthest", "point_cloud.crop_high": (1.0, 1.0, 0.0)},
    )
    for sample in all_samples(config, statistics):
        assert np.all(sample["point_cloud"][:, 2] <= 0.0)


def test_empty_crop_is_a_clear_error(pc_setup):
    import tensorflow as tf

    config, statistics, _ = pc_setup
    config = small_config(
        {"pc": config.datasets.pc.path},
        **{"point_cloud.crop_low": (5.0, 5.0, 5.0), "point_cloud.crop_high": (6.0, 6.0, 6.0)},
    )
    with pytest.raises(tf.errors.OpError, match="pc_0 step 0: empty after the crop"):
        all_samples(config, statistics)


def test_mixture_with_a_2d_dataset_masks_the_point_branch(data_root, tmp_path):
    config = small_config({"pc": data_root["pc"]["dir"], "flat": data_root["flat"]["dir"]})
    config.datasets.pc.weight = 3.0
    statistics = pipeline.load_or_compute_statistics(config, str(tmp_path))
    counts = np.zeros(2, int)
    for batch in itertools.islice(pipeline.numpy_batches(pipeline.make_dataset(config, "train", statistics, 0, 1)), 25):
        # sorted names: flat = 0, pc = 1
        np.testing.assert_array_equal(batch["point_cloud_valid"], batch["dataset_index"] == 1)
        assert not batch["point_cloud"][~batch["point_cloud_valid"]].any()
        np.testing.assert_array_equal(batch["point_mask"].any(-1), batch["point_cloud_valid"])
        assert all(p.startswith("flat_") for p in batch["file_path"][batch["dataset_index"] == 0])
        counts += np.bincount(batch["dataset_index"], minlength=2)
    assert counts[1] > 2 * counts[0] > 0  # 3:1 weights over 100 samples


def test_statistics_are_saved_and_reused(pc_setup, data_root):
    config, statistics, workdir = pc_setup
    with open(f"{workdir}/{STATISTICS_FILE}") as f:
        saved = json.load(f)
    assert saved["normalization"] == {"state": "mean_std", "action": "min_max"}  # DexVLA's
    entry = saved["datasets"]["pc"]
    assert entry["num_episodes"] == len(LENGTHS) and entry["num_steps"] == sum(LENGTHS)
    actions = np.concatenate([e["action"] for e in data_root["pc"]["episodes"].values()])
    np.testing.assert_allclose(entry["action"]["mean"], actions.mean(0), rtol=1e-5)
    reloaded = pipeline.load_or_compute_statistics(config, workdir)
    np.testing.assert_array_equal(reloaded["datasets"]["pc"]["state"]["std"],
                                  statistics["datasets"]["pc"]["state"]["std"])
    with pytest.raises(ValueError, match="statistics are for normalization .*'state': 'mean_std'"):
        pipeline.load_or_compute_statistics(small_config({"pc": "x"}, **{"normalization.state": "min_max"}), workdir)
    # A file written before the split (one method for both) still reads, and is checked the same way.
    legacy = {**statistics, "normalization": "min_max"}
    pipeline.check_statistics(legacy, small_config({"pc": "x"}, **{"normalization.state": "min_max"}))
    with pytest.raises(ValueError, match="statistics are for normalization"):
        pipeline.check_statistics(legacy, config)
    with pytest.raises(ValueError, match=r"no entry for datasets \['other'\]"):
        pipeline.check_statistics(statistics, small_config({"other": "x"}))


def test_min_max_normalisation_spans_minus_one_to_one(data_root, tmp_path):
    config = small_config({"pc": data_root["pc"]["dir"]}, **{"normalization.state": "min_max"})
    statistics = pipeline.load_or_compute_statistics(config, str(tmp_path))
    samples = all_samples(config, statistics)
    states = np.stack([s["state"] for s in samples])
    np.testing.assert_allclose(states.min(0), -1, atol=1e-5)
    np.testing.assert_allclose(states.max(0), 1, atol=1e-5)
    # Actions (min_max by default) stay inside the sampler's clip range [-1, 1] and reach both ends.
    actions = np.stack([s["actions"] for s in samples]).reshape(-1, statistics["datasets"]["pc"]["action"]["min"].size)
    np.testing.assert_allclose(actions.min(0), -1, atol=1e-5)
    np.testing.assert_allclose(actions.max(0), 1, atol=1e-5)


@pytest.mark.parametrize("stride", [0, -2])
def test_frame_stride_must_be_a_positive_integer(stride):
    with pytest.raises(ValueError, match="config.frame_stride"):
        pipeline.validate_data_config(small_config({"x": "/d"}, frame_stride=stride))


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"shuffle_bufer": 3}, r"unknown keys \['shuffle_bufer'\]"),
        ({"point_cloud.n_points": 3}, r"config.point_cloud: unknown keys \['n_points'\]"),
        ({"point_cloud.sampling": "random"}, "config.point_cloud.sampling"),
        ({"normalization.state": "zscore"}, "normalization.state: expected one of"),
        ({"normalization.action": "mean_std"},
         r"config.normalization.action: 'mean_std' cannot be sampled back.*clips"),
        ({"val_fraction": 1.0}, "config.val_fraction"),
        ({"batch_size": 3}, "multiple of the 2 hosts"),
        ({"datasets.pc.path": ""}, "config.datasets.pc.path: empty"),
    ],
)
def test_config_errors_name_the_key(overrides, message):
    config = small_config({"pc": "somewhere"})
    for key, value in overrides.items():
        set_key(config, key, value)
    with pytest.raises(ValueError, match=message):
        pipeline.validate_data_config(config, process_count=2)


def test_normalization_given_as_one_string_is_an_error_naming_the_section():
    # A config file that builds the data section from a plain dict, in the old one-string form.
    plain = small_config({"pc": "somewhere"}).to_dict()
    plain["normalization"] = "min_max"
    with pytest.raises(ValueError, match=r"config.normalization: expected a section with keys \['action', 'state'\]"):
        pipeline.validate_data_config(ml_collections.ConfigDict(plain))


def test_missing_camera_and_too_many_point_channels(data_root, pc_setup):
    _, statistics, _ = pc_setup
    config = small_config({"pc": data_root["pc"]["dir"]}, cameras=("top", "left"))
    with pytest.raises(ValueError, match=r"no cameras \['left'\]"):
        pipeline.make_dataset(config, "train", statistics, 0, 1)
    flat = small_config({"flat": data_root["flat"]["dir"]})
    flat_stats = {"normalization": statistics["normalization"], "datasets": {"flat": statistics["datasets"]["pc"]}}
    first = next(pipeline.numpy_batches(pipeline.make_dataset(flat, "train", flat_stats, 0, 1)))
    assert first["point_cloud"].shape == (4, 16, 3)


def test_split_episodes_is_seeded_and_complete():
    a = pipeline.split_episodes(20, 0.1, seed=3)
    assert len(a["val"]) == 2 and len(a["train"]) == 18
    assert sorted(np.concatenate([a["train"], a["val"]]).tolist()) == list(range(20))
    np.testing.assert_array_equal(a["val"], pipeline.split_episodes(20, 0.1, seed=3)["val"])
    with pytest.raises(ValueError, match="leaves no training episode"):
        pipeline.split_episodes(1, 0.1, seed=0)


def test_statistics_of_another_width_than_the_model_are_named():
    unit = {"mean": np.zeros(14, np.float32), "std": np.ones(14, np.float32)}
    statistics = {"normalization": {"state": "mean_std", "action": "min_max"},
                  "datasets": {"bridge": {"state": dict(unit), "action": {"min": np.zeros(7), "max": np.ones(7)}}}}
    pipeline.check_statistics_dimensions(statistics, 14, 7)
    with pytest.raises(ValueError, match=r"'bridge' has action vectors of 7 values, .* expects 14 "
                                         r"\(config.model.expert.action_dim\)"):
        pipeline.check_statistics_dimensions(statistics, 14, 14)
