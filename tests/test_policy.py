"""The Policy object without training: a tiny random PointVLA saved, loaded, sampled, and refusing bad input."""

import dataclasses
import json
import os

import jax
import numpy as np
import pytest
from policy_helpers import random_policy

from configs.tiny import get_config
from pointvla_jax.data import synthetic
from pointvla_jax.data.normalization import normalize, unnormalize
from pointvla_jax.models.inference_layout import InferenceParams
from pointvla_jax.models.parameters import reconcile_injector
from pointvla_jax.models.pointvla import sample_actions
from pointvla_jax.policy import BasePolicy, Policy
from pointvla_jax.policy.batches import flatten_images, policy_batch
from pointvla_jax.policy.export import SPEC_FILE, spec_from_config

NUM_REAL_POINTS = 40  # fewer than the tiny config's 256: every real point is kept, the rest masked repeats


def _statistics(rng):
    def summary(dim):
        low = rng.uniform(-1.0, 0.0, dim).astype(np.float32)
        return {"mean": rng.normal(size=dim).astype(np.float32), "std": rng.uniform(0.5, 2, dim).astype(np.float32),
                "min": low, "max": (low + rng.uniform(0.5, 2, dim)).astype(np.float32)}

    return {"normalization": {"state": "mean_std", "action": "min_max"},
            "datasets": {"main": {"state": summary(14), "action": summary(14)}}}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    config = get_config()
    processor_dir = str(tmp_path_factory.mktemp("processor"))
    config.processor.path = processor_dir
    processor, model, params = random_policy(config, processor_dir)
    # A fresh expert predicts zero noise (adaLN-Zero init) and a fresh injector changes nothing: perturb the
    # whole expert so the tests see its blocks and the points.
    params = jax.tree_util.tree_map(np.asarray, params)
    noise = np.random.default_rng(0)
    params["expert"] = jax.tree_util.tree_map(
        lambda x: (x + 0.05 * noise.standard_normal(x.shape)).astype(np.float32), params["expert"])
    policy = Policy(model, params, _statistics(noise), processor_dir, spec_from_config(config, True), reasoning=False)
    return dict(config=config, policy=policy, root=tmp_path_factory.mktemp("exports"))


def _observation(seed=0, **changes):
    rng = np.random.default_rng(seed)
    points = rng.uniform(-0.4, 0.4, (NUM_REAL_POINTS, 3)).astype(np.float32)
    points[:, 2] = rng.uniform(0.0, 0.4, NUM_REAL_POINTS)
    observation = {"state": rng.normal(size=14).astype(np.float32),
                   "images": {"top": rng.integers(0, 256, (56, 56, 3), np.uint8),
                              "wrist": rng.integers(0, 256, (56, 56, 3), np.uint8)},
                   "prompt": synthetic.INSTRUCTION, "point_cloud": points}
    observation.update(changes)
    return observation


def test_metadata_describes_the_inputs(tiny):
    meta = tiny["policy"].metadata
    assert meta["cameras"] == {"top": [56, 56], "wrist": [28, 28]}
    assert (meta["state_dim"], meta["action_dim"], meta["action_horizon"]) == (14, 14, 16)
    assert meta["point_cloud"] == {"point_dim": 3, "num_points": 256, "crop_low": [-0.6, -0.6, -0.05],
                                   "crop_high": [0.6, 0.6, 0.5], "sampling": "uniform", "depth_cameras": None}


def test_policy_is_a_base_policy_and_its_example_observation_samples(tiny):
    policy = tiny["policy"]
    assert isinstance(policy, BasePolicy)  # the protocol serve.PolicyClient follows too
    example = policy.example_observation(seed=3)
    assert {c: image.shape[:2] for c, image in example["images"].items()} == {
        c: tuple(size) for c, size in policy.metadata["cameras"].items()}
    assert policy.sample(example, rng=jax.random.PRNGKey(0)).shape == (
        policy.metadata["action_horizon"], policy.metadata["action_dim"])
    float_chw = dict(example, images={c: np.moveaxis(i, -1, 0) / np.float32(255) for c, i in example["images"].items()})
    np.testing.assert_array_equal(policy.sample(float_chw, rng=jax.random.PRNGKey(0)),
                                  policy.sample(example, rng=jax.random.PRNGKey(0)))


def test_save_load_round_trip_gives_the_same_actions(tiny):
    policy = tiny["policy"]
    directory = policy.save(str(tiny["root"] / "round_trip"))
    loaded = Policy.load(directory, reasoning=False)  # no training config: the export describes itself
    assert loaded.metadata == policy.metadata and loaded.spec == policy.spec
    assert loaded.model.config == policy.model.config
    jax.tree_util.tree_map(np.testing.assert_array_equal, loaded.params, policy.params)
    key = jax.random.PRNGKey(3)
    actions = policy.sample(_observation(), rng=key)
    assert actions.dtype == np.float32 and actions.shape == (16, 14)
    np.testing.assert_array_equal(loaded.sample(_observation(), rng=key), actions)
    # An export is replaced only on request, whole, even by the policy loaded from it.
    with pytest.raises(ValueError, match="exists; pass --overwrite"):
        loaded.save(directory)
    loaded.save(directory, overwrite=True)
    np.testing.assert_array_equal(Policy.load(directory, reasoning=False).sample(_observation(), rng=key), actions)
    # The same seed gives the same stream of calls; the stream moves on between calls.
    first = Policy.load(directory, reasoning=False, seed=5)
    second = Policy.load(directory, reasoning=False, seed=5)
    a, b = first.sample(_observation()), first.sample(_observation())
    assert not np.allclose(a, b)
    np.testing.assert_array_equal(second.sample(_observation()), a)


def test_sample_is_the_low_level_sampler_in_robot_units(tiny):
    policy = tiny["policy"]
    observation = _observation(seed=1)
    key = jax.random.PRNGKey(11)
    stats = policy.statistics["datasets"]["main"]
    num_points = policy.spec.point_cloud.num_points
    points = np.zeros((1, num_points, 3), np.float32)
    points[0, :NUM_REAL_POINTS] = observation["point_cloud"]
    raw = {"images": {c: image[None] for c, image in observation["images"].items()},
           "language_instruction": [observation["prompt"]],
           "state": normalize(observation["state"][None], stats["state"], "mean_std").astype(np.float32),
           "point_cloud": points, "point_mask": np.arange(num_points)[None] < NUM_REAL_POINTS}
    batch = flatten_images(policy_batch(raw, policy.processor, train=False, use_points=True))
    low_level = sample_actions(policy.model, policy.params, key, batch, reasoning=False).actions
    expected = unnormalize(np.asarray(low_level[0]), stats["action"], "min_max")
    np.testing.assert_allclose(policy.sample(observation, rng=key), expected, rtol=1e-6, atol=1e-6)
    # It ran on the inference layout; a reasoning policy keeps its VLM plain (decoding is slower transposed).
    assert isinstance(policy.inference_params["expert"], InferenceParams)
    assert isinstance(policy.inference_params["vlm"], InferenceParams) != policy.reasoning
    # Points matter (the perturbed injector), and a batch has one chunk per observation.
    moved = _observation(seed=1, point_cloud=observation["point_cloud"] * 0.5)
    assert not np.allclose(policy.sample(moved, rng=key), expected)
    assert policy.sample_batch([observation, moved], rng=key).shape == (2, 16, 14)


def test_point_mask_drops_entries_before_the_crop(tiny):
    policy, key = tiny["policy"], jax.random.PRNGKey(2)
    observation = _observation(seed=4)
    padded = np.concatenate([observation["point_cloud"], np.full((10, 3), 0.1, np.float32)])
    masked = _observation(seed=4, point_cloud=padded, point_mask=np.arange(len(padded)) < NUM_REAL_POINTS)
    np.testing.assert_array_equal(policy.sample(masked, rng=key), policy.sample(observation, rng=key))


def test_an_empty_cloud_is_an_error_or_with_no_points_the_2d_expert(tiny):
    policy, key = tiny["policy"], jax.random.PRNGKey(6)
    nothing_in_the_box = _observation(seed=2, point_cloud=np.full((5, 3), 9.0, np.float32))
    with pytest.raises(ValueError, match="empty after the crop.*empty_point_cloud=.no_points. reads it as a 2D-only"):
        policy.sample(nothing_in_the_box, rng=key)
    with pytest.raises(ValueError, match=r"empty_point_cloud: expected one of \('error', 'no_points'\)"):
        Policy(policy.model, policy.params, policy.statistics, policy.processor_dir, policy.spec,
               processor=policy.processor, empty_point_cloud="skip")
    blind = Policy(policy.model, policy.params, policy.statistics, policy.processor_dir, policy.spec,
                   reasoning=policy.reasoning, processor=policy.processor, empty_point_cloud="no_points")
    # An all-False mask: the injector adds nothing, so the chunk is the same expert's without its injector;
    # masked-out entries (an all-False point_mask) are read the same way.
    without_injector = policy.with_expert(inject_blocks=()).sample(_observation(seed=2), rng=key)
    np.testing.assert_allclose(blind.sample(nothing_in_the_box, rng=key), without_injector, rtol=1e-6, atol=1e-6)
    all_masked = _observation(seed=2, point_mask=np.zeros(NUM_REAL_POINTS, bool))
    np.testing.assert_allclose(blind.sample(all_masked, rng=key), without_injector, rtol=1e-6, atol=1e-6)
    assert blind.with_expert(skip_blocks=(1,)).empty_point_cloud == "no_points"
    # A cloud with points in the box is read as before.
    np.testing.assert_array_equal(blind.sample(_observation(seed=2), rng=key),
                                  policy.sample(_observation(seed=2), rng=key))


BAD_OBSERVATIONS = {
    "missing state": (lambda o: {k: v for k, v in o.items() if k != "state"}, r"missing key\(s\) \['state'\]"),
    "state shape": (lambda o: dict(o, state=np.zeros(7, np.float32)), r"observation\['state'\].*\(14,\)"),
    "state nan": (lambda o: dict(o, state=np.full(14, np.nan, np.float32)), r"observation\['state'\].*finite"),
    "missing camera": (lambda o: dict(o, images={"top": o["images"]["top"]}), r"images.*missing \['wrist'\]"),
    "unknown camera": (lambda o: dict(o, images=dict(o["images"], belly=o["images"]["top"])),
                       r"images.*unknown \['belly'\]"),
    "image dtype": (lambda o: dict(o, images=dict(o["images"], top=o["images"]["top"].astype(np.float32))),
                    r"images.top.*uint8"),
    "prompt type": (lambda o: dict(o, prompt=3), r"observation\['prompt'\]: expected a str"),
    "no points": (lambda o: {k: v for k, v in o.items() if k != "point_cloud"},
                  r"observation\['point_cloud'\]: missing"),
    "points shape": (lambda o: dict(o, point_cloud=np.zeros((5, 4), np.float32)), r"point_cloud.*\(N, 3\) or \(N, 6\)"),
    "points nan": (lambda o: dict(o, point_cloud=np.full((5, 3), np.nan, np.float32)), r"point_cloud.*NaN"),
    "empty after crop": (lambda o: dict(o, point_cloud=np.full((5, 3), 9.0, np.float32)),
                         r"point_cloud.*empty after the crop"),
    "mask shape": (lambda o: dict(o, point_mask=np.ones(3, bool)), r"observation\['point_mask'\]"),
    # A misspelt key is refused by name, as the server refuses it, not read as an unmasked cloud.
    "unknown key": (lambda o: dict(o, points_mask=np.ones(NUM_REAL_POINTS, bool)),
                    r"unknown key\(s\) \['points_mask'\]"),
    "depth without cameras": (lambda o: {**{k: v for k, v in o.items() if k != "point_cloud"},
                                         "depth": {"top": np.ones((4, 4), np.uint16)}},
                              r"observation\['depth'\].*describes no depth cameras.*calibration=FILE"),
}


@pytest.mark.parametrize("case", sorted(BAD_OBSERVATIONS))
def test_bad_observations_are_refused(tiny, case):
    change, message = BAD_OBSERVATIONS[case]
    with pytest.raises(ValueError, match=message):
        tiny["policy"].sample(change(_observation()), rng=jax.random.PRNGKey(0))


def test_old_export_loads_with_its_training_config(tiny):
    policy = tiny["policy"]
    directory = policy.save(str(tiny["root"] / "old"))
    os.remove(os.path.join(directory, SPEC_FILE))
    with pytest.raises(ValueError, match="has no policy.json.*config=training_config"):
        Policy.load(directory)
    loaded = Policy.load(directory, reasoning=False, config=tiny["config"])
    assert loaded.spec == policy.spec
    key = jax.random.PRNGKey(1)
    np.testing.assert_array_equal(loaded.sample(_observation(), rng=key), policy.sample(_observation(), rng=key))
    with pytest.raises(ValueError, match="not a policy export"):
        Policy.load(str(tiny["root"]))


def test_with_expert_skips_blocks_and_drops_the_point_branch(tiny):
    policy, key = tiny["policy"], jax.random.PRNGKey(4)
    full = policy.sample(_observation(), rng=key)
    skipped = policy.with_expert(skip_blocks=(1,))
    assert skipped.params["vlm"] is policy.params["vlm"]
    assert not np.allclose(skipped.sample(_observation(), rng=key), full)
    flat = policy.with_expert(inject_blocks=())
    assert flat.metadata["point_cloud"] is None and "injector" not in flat.params["expert"]
    no_points = {k: v for k, v in _observation().items() if k != "point_cloud"}
    assert flat.sample(no_points, rng=key).shape == (16, 14)


def test_warmup_does_not_move_the_rng_stream(tiny):
    policy = tiny["policy"]
    warmed = Policy(policy.model, policy.params, policy.statistics, policy.processor_dir, policy.spec,
                    reasoning=False, seed=9, processor=policy.processor)
    fresh = Policy(policy.model, policy.params, policy.statistics, policy.processor_dir, policy.spec,
                   reasoning=False, seed=9, processor=policy.processor)
    warmed.warmup(batch_size=1)
    np.testing.assert_array_equal(warmed.sample(_observation()), fresh.sample(_observation()))


def test_reconcile_injector_adds_keeps_checks_and_drops(tiny):
    expert = tiny["policy"].model.config.expert
    params = tiny["policy"].params["expert"]
    vanilla = {k: v for k, v in params.items() if k != "injector"}
    assert "injector" in reconcile_injector(expert, vanilla, 0)
    assert reconcile_injector(expert, params)["injector"] is params["injector"]
    assert "injector" not in reconcile_injector(dataclasses.replace(expert, inject_blocks=()), params)
    with pytest.raises(ValueError, match="DIR: its point injector does not fit inject_blocks=\\(1,\\)"):
        reconcile_injector(dataclasses.replace(expert, inject_blocks=(1,)), params, source="DIR")


# A depth camera 1 m above the table's centre looking straight down (OpenCV axes: x right, y down, z forward),
# 40x32 pixels, with RealSense-like Brown-Conrady distortion; raw uint16 depth in millimetres.
DOWN = [[1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 1.0], [0.0, 0.0, 0.0, 1.0]]
CALIBRATION = {"cameras": {"overhead": {
    "width": 40, "height": 32, "fx": 30.0, "fy": 30.0, "cx": 19.5, "cy": 15.5,
    "distortion": {"model": "brown_conrady", "coeffs": [0.05, -0.02, 0.001, -0.001, 0.0]},
    "depth_scale": 0.001, "min_depth": 0.1, "max_depth": 3.0, "extrinsics": DOWN, "convention": "opencv"}}}


def _depth_policy(tiny, tmp_path, calibration=CALIBRATION):
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(calibration))
    config = tiny["config"].copy_and_resolve_references()
    config.data.point_cloud.calibration = str(path)
    policy = tiny["policy"]
    spec = spec_from_config(config, True)
    return Policy(policy.model, policy.params, policy.statistics, policy.processor_dir, spec,
                  reasoning=False, processor=policy.processor), path


def _table_depth(height_mm: int) -> np.ndarray:
    """The overhead camera's uint16 (32, 40) frame of a table 1 m below it with a box `height_mm` tall on
    its centre, and a few pixels without a measurement (0)."""
    depth = np.full((32, 40), 1000, np.uint16)
    depth[12:20, 15:25] = 1000 - height_mm
    depth[0, :5] = 0
    return depth


def test_a_policy_with_depth_cameras_builds_its_cloud_from_raw_depth(tiny, tmp_path):
    policy, path = _depth_policy(tiny, tmp_path)
    assert policy.metadata["point_cloud"]["depth_cameras"] == {"overhead": [32, 40]}
    frame = _table_depth(150)
    observation = {k: v for k, v in _observation(seed=3).items() if k != "point_cloud"}
    key = jax.random.PRNGKey(4)
    actions = policy.sample(dict(observation, depth={"overhead": frame}), rng=key)
    # The same cloud sent as points (the pipeline's cropped cloud) gives the same chunk: one preprocessing.
    cloud = policy.depth_pipeline.fused_cloud({"overhead": frame})
    # The frame's edges lie outside the crop box (x, y within 0.6 m), the 5 unmeasured pixels give nothing.
    assert 1000 < len(cloud) < 32 * 40 - 5 and np.all(np.abs(cloud[:, :2]) <= 0.6)
    assert np.isclose(cloud[:, 2].max(), 0.15, atol=1e-6) and np.isclose(cloud[:, 2].min(), 0.0, atol=1e-6)
    np.testing.assert_array_equal(policy.sample(dict(observation, point_cloud=cloud), rng=key), actions)
    # Metric float32 depth is the same frame.
    np.testing.assert_array_equal(
        policy.sample(dict(observation, depth={"overhead": frame.astype(np.float32) / 1000}), rng=key), actions)
    # The description travels with the export; a calibration file given at load replaces it by name.
    directory = policy.save(str(tmp_path / "export"))
    loaded = Policy.load(directory, reasoning=False)
    assert loaded.spec == policy.spec
    np.testing.assert_array_equal(loaded.sample(dict(observation, depth={"overhead": frame}), rng=key), actions)
    moved = json.loads(path.read_text())
    moved["cameras"]["overhead"]["extrinsics"][2][3] = 1.05  # the camera 5 cm higher: the box reads 5 cm lower
    other = tmp_path / "moved.json"
    other.write_text(json.dumps(moved))
    relocated = Policy.load(directory, reasoning=False, calibration=str(other))
    assert np.isclose(relocated.depth_pipeline.fused_cloud({"overhead": frame})[:, 2].max(), 0.2, atol=1e-6)
    with pytest.raises(ValueError, match="calibration=.*does not exist"):
        Policy.load(directory, reasoning=False, calibration=str(tmp_path / "nowhere.json"))


DEPTH_FAULTS = {
    "depth and points": (lambda o: dict(o, point_cloud=np.zeros((4, 3), np.float32)), r"either 'depth'.*not both"),
    "unknown camera": (lambda o: dict(o, depth={"overhead": _table_depth(0), "belly": _table_depth(0)}),
                       r"depth cameras are \['overhead'\]; missing \[\], unknown \['belly'\]"),
    "missing camera": (lambda o: dict(o, depth={}), r"missing \['overhead'\]"),
    "wrong shape": (lambda o: dict(o, depth={"overhead": np.ones((40, 32), np.uint16)}), r"overhead.*\(32, 40\)"),
    "wrong dtype": (lambda o: dict(o, depth={"overhead": np.ones((32, 40), np.int64)}), r"overhead.*dtype"),
    "metres as raw units": (lambda o: dict(o, depth={"overhead": np.full((32, 40), 1000.0, np.float32)}),
                            r"is the depth in millimetres\?"),
    "all invalid": (lambda o: dict(o, depth={"overhead": np.zeros((32, 40), np.uint16)}),
                    r"empty after the crop"),
}


@pytest.mark.parametrize("case", sorted(DEPTH_FAULTS))
def test_bad_depth_observations_are_refused_by_name(tiny, tmp_path, case):
    policy, _ = _depth_policy(tiny, tmp_path)
    change, message = DEPTH_FAULTS[case]
    observation = {k: v for k, v in _observation().items() if k != "point_cloud"}
    with pytest.raises(ValueError, match=message):
        policy.sample(change(dict(observation, depth={"overhead": _table_depth(100)})), rng=jax.random.PRNGKey(0))


def test_calibration_faults_are_named_when_the_config_is_checked(tiny, tmp_path):
    from pointvla_jax.data.pipeline import validate_data_config

    def check(calibration, **keys):
        path = tmp_path / "faulty.json"
        path.write_text(json.dumps(calibration))
        config = tiny["config"].copy_and_resolve_references()
        config.data.datasets.main.path = "unused/1.0.0"
        config.data.point_cloud.calibration = str(path)
        config.data.point_cloud.update(keys)
        validate_data_config(config.data, where="config.data")

    camera = CALIBRATION["cameras"]["overhead"]
    sheared = [row[:] for row in DOWN]
    sheared[0][1] = 0.3
    cases = [({"cameras": {"overhead": {k: v for k, v in camera.items() if k != "fx"}}}, {}, r"missing.*'fx'"),
             ({"cameras": {"overhead": dict(camera, extrinsics=sheared)}}, {}, r"not a rigid transform"),
             ({"cameras": {"overhead": dict(camera, cx=55.0)}}, {}, r"principal point.*centre of the 40x32"),
             ({**CALIBRATION, "lens": {}}, {}, r"unknown key\(s\) \['lens'\]"),
             (CALIBRATION, {"cameras": ("side",)}, r"no camera\(s\) \['side'\]")]
    for calibration, keys, message in cases:
        with pytest.raises(ValueError, match=r"config\.data\.point_cloud\.calibration: .*" + message):
            check(calibration, **keys)

def test_a_state_far_outside_the_statistics_never_becomes_a_nan_action(tiny, caplog):
    """Issue 37: a finite but absurd state (1e30) gave a chunk of NaN without a word; now the chunk is refused,
    naming the state entry with its statistic, and a state only far outside is logged once, its chunk returned."""
    from pointvla_jax.policy.action_checks import NonFiniteActionError

    policy = tiny["policy"]
    stats = policy.statistics["datasets"]["main"]["state"]
    far = _observation(state=(stats["mean"] + 50 * stats["std"]).astype(np.float32))
    with caplog.at_level("WARNING", logger="pointvla_jax.policy.policy"):
        actions = policy.sample(far, rng=jax.random.PRNGKey(0))
        policy.sample(far, rng=jax.random.PRNGKey(0))
    assert np.isfinite(actions).all()
    warned = sorted(r.getMessage() for r in caplog.records if "far outside the data" in r.getMessage())
    assert len(warned) == 14 and "observation['state'][0] = " in warned[0] and "50 standard deviations" in warned[0]
    absurd = _observation(state=np.full(14, 1e30, np.float32))
    with pytest.raises(NonFiniteActionError, match=r"not returned; the input that drove it out of range: "
                                                   r"observation\['state'\]\[\d+\] = 1e\+30 is .* standard "
                                                   r"deviations from the mean of dataset 'main' \(mean .*, std"):
        policy.sample(absurd, rng=jax.random.PRNGKey(0))


def test_previous_actions_far_outside_are_named_when_the_chunk_is_not_finite(tiny):
    from pointvla_jax.models.sampling import RealtimeChunking
    from pointvla_jax.policy.action_checks import NonFiniteActionError, check_chunk

    policy = tiny["policy"]
    horizon, action_dim = policy.model.config.expert.horizon, policy.model.config.expert.action_dim
    previous = np.full((horizon // 2, action_dim), 1e20, np.float32)
    realtime = RealtimeChunking(previous, delay=1, execute_horizon=horizon - horizon // 2)
    with pytest.raises(NonFiniteActionError, match=r"realtime\.previous_actions\[\d+\]\[\d+\] = 1e\+20 is .* "
                                                   r"half-ranges from the centre of the range"):
        policy.sample(_observation(), rng=jax.random.PRNGKey(0), realtime=realtime)
    # A NaN chunk with no input out of range (damaged params) is refused too, saying so.
    with pytest.raises(NonFiniteActionError, match="no input is far outside"):
        check_chunk(np.full((horizon, action_dim), np.nan))


def test_an_export_with_a_deleted_params_file_is_named_as_damaged(tiny):
    from pointvla_jax.core.errors import CheckpointError

    export = tiny["policy"].save(str(tiny["root"] / "damaged"))
    files = [os.path.join(folder, name) for folder, _, names in os.walk(os.path.join(export, "params"))
             for name in names]
    os.remove(max(files, key=os.path.getsize))  # the data file, not orbax's metadata
    with pytest.raises(CheckpointError, match=r"params: the params cannot be read \(.*\); a file under it is "
                                              r"missing or damaged"):
        Policy.load(export)
