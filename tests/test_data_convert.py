"""HDF5 (ACT/DexVLA layout) → RLDS conversion, good and bad files."""

import io
import os
import re

import h5py
import numpy as np
import pytest
from data_helpers import CAMERAS, IMAGE_SIZE, tiny_episode

from pointvla_jax.data.convert_hdf5 import convert_folder, main


def write_hdf5(path, episode, depth=False, compress=False, drop=()):
    """Writes an episode dict (data_helpers) in the ACT/DexVLA HDF5 layout."""
    with h5py.File(path, "w") as root:
        root["action"] = episode["action"]
        root["language_raw"] = np.array([episode["language_instruction"].encode()])
        root["substep_reasonings"] = np.array([r.encode() for r in episode["reasoning"]])
        observations = root.create_group("observations")
        observations["qpos"] = episode["state"]
        images = observations.create_group("images")
        for cam in CAMERAS:
            if compress:
                from PIL import Image

                encoded = []
                for frame in episode["images"][cam]:
                    buffer = io.BytesIO()
                    Image.fromarray(frame).save(buffer, format="PNG")
                    encoded.append(np.frombuffer(buffer.getvalue(), np.uint8))
                padded = np.zeros((len(encoded), max(map(len, encoded)) + 7), np.uint8)
                for i, e in enumerate(encoded):
                    padded[i, : len(e)] = e
                images[cam] = padded
                root.attrs["compress"] = True
            else:
                images[cam] = episode["images"][cam]
        if depth:
            length = len(episode["state"])
            for group in ("depth", "intrinsics", "extrinsics"):
                observations.create_group(group)
            observations["depth/top"] = np.full((length, *IMAGE_SIZE), 0.5, np.float32)
            observations["intrinsics/top"] = np.array([[4.0, 0, 5], [0, 4, 4], [0, 0, 1]])
            observations["extrinsics/top"] = np.eye(4)
        elif "point_cloud" in episode:
            observations["point_cloud"] = np.stack(
                [c[:20] for c in episode["point_cloud"]]
            )  # a stored (T, N, 3) array
        for key in drop:
            del root[key]


@pytest.fixture(scope="module")
def hdf5_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("hdf5")
    write_hdf5(folder / "episode_0.hdf5", tiny_episode(4, 0, 3, "e0"))
    write_hdf5(folder / "episode_1.hdf5", tiny_episode(3, 1, 3, "e1"), depth=True)
    write_hdf5(folder / "episode_2.hdf5", tiny_episode(5, 2, 3, "e2"), compress=True)
    (folder / "corrupt.hdf5").write_bytes(b"\x89HDF\r\n\x1a\n this is not really hdf5")
    mismatched = tiny_episode(5, 3, 3, "mm")
    mismatched["action"] = mismatched["action"][:4]
    write_hdf5(folder / "mismatched.hdf5", mismatched)
    write_hdf5(folder / "no_qpos.hdf5", tiny_episode(3, 4, 3, "nq"), drop=("observations/qpos",))
    nan = tiny_episode(3, 5, 3, "nan")
    nan["state"][2, 1] = np.nan
    write_hdf5(folder / "has_nan.h5", nan)
    return folder


def test_good_files_convert_and_bad_ones_are_reported(hdf5_dir, tmp_path, capsys):
    import tensorflow_datasets as tfds

    status = main(["--input", str(hdf5_dir), "--output", str(tmp_path), "--name", "act"])
    out = capsys.readouterr().out
    assert status == 0
    assert "converted 3 episode(s), skipped 4" in out
    assert "SKIPPED corrupt.hdf5: OSError" in out
    assert "SKIPPED mismatched.hdf5: EpisodeError" in out and "action has 4 steps, expected 5" in out
    assert "SKIPPED no_qpos.hdf5: HDF5LayoutError" in out and "missing HDF5 key /observations/qpos" in out
    assert "SKIPPED has_nan.h5: EpisodeError" in out and "state contains NaN" in out

    assert os.listdir(tmp_path) == ["act"]  # no staging folder left
    builder = tfds.builder_from_directory(str(tmp_path / "act" / "1.0.0"))
    assert builder.info.splits["train"].num_examples == 3
    episodes = list(builder.as_dataset(split="train"))
    lengths = [len(list(e["steps"])) for e in episodes]
    assert lengths == [4, 3, 5]
    steps = list(episodes[0]["steps"])
    source = tiny_episode(4, 0, 3, "e0")
    np.testing.assert_array_equal(steps[2]["observation"]["image_wrist"].numpy(), source["images"]["wrist"][2])
    np.testing.assert_array_equal(steps[2]["observation"]["point_cloud"].numpy(), source["point_cloud"][2][:20])
    assert steps[0]["language_instruction"].numpy().decode() == "task of e0"
    assert steps[3]["reasoning"].numpy().decode() == "e0 step 3"
    # Back-projected from depth 0.5 everywhere: one point per pixel on the plane z = 0.5.
    cloud = list(episodes[1]["steps"])[0]["observation"]["point_cloud"].numpy()
    assert cloud.shape == (IMAGE_SIZE[0] * IMAGE_SIZE[1], 3)
    np.testing.assert_allclose(cloud[:, 2], 0.5)
    # Compressed (PNG bytes) images decode to the originals.
    third = list(episodes[2]["steps"])[4]["observation"]["image_top"].numpy()
    np.testing.assert_array_equal(third, tiny_episode(5, 2, 3, "e2")["images"]["top"][4])


def test_nothing_written_when_no_file_converts(tmp_path):
    bad = tmp_path / "in"
    bad.mkdir()
    (bad / "x.hdf5").write_bytes(b"garbage")
    out = tmp_path / "out"
    report = convert_folder(str(bad), str(out), "none", progress=False)
    assert report.dataset_dir is None and report.converted == []
    assert [os.path.basename(p) for p, _ in report.skipped] == ["x.hdf5"]
    assert not out.exists() or os.listdir(out) == []
    assert main(["--input", str(bad), "--output", str(out)]) == 1


def test_strict_fails_on_skipped_files(hdf5_dir, tmp_path):
    assert main(["--input", str(hdf5_dir), "--output", str(tmp_path), "--strict", "--point-dim", "3"]) == 1


def test_existing_dataset_needs_overwrite(hdf5_dir, tmp_path, capsys):
    args = ["--input", str(hdf5_dir), "--output", str(tmp_path), "--name", "twice"]
    assert main(args) == 0
    assert main(args) == 2
    assert "twice/1.0.0 exists; pass --overwrite" in capsys.readouterr().err
    assert main(args + ["--overwrite"]) == 0


def test_missing_input_folder_is_an_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a folder"):
        convert_folder(str(tmp_path / "nope"), str(tmp_path), "x")


def test_an_odd_first_file_is_skipped_and_the_majority_schema_kept(tmp_path, capsys):
    folder = tmp_path / "in"
    folder.mkdir()
    odd = tiny_episode(3, 7, 3, "odd")  # the wrist camera dropped below
    for index in range(3):
        write_hdf5(folder / f"b_{index}.hdf5", tiny_episode(3 + index, 10 + index, 3, f"g{index}"))
    write_hdf5(folder / "a_odd.hdf5", odd, drop=("observations/images/wrist",))
    status = main(["--input", str(folder), "--output", str(tmp_path / "out"), "--name", "mixed"])
    out = capsys.readouterr().out
    assert status == 0
    assert "converted 3 episode(s), skipped 1" in out
    assert "schema: cameras ['top', 'wrist'] 8x10, state 4, action 3, point_dim 3" in out
    assert ("SKIPPED a_odd.hdf5: schema differs from the majority (3 of 4 episodes): "
            "cameras ('top',) vs ('top', 'wrist')") in out


def test_strict_writes_nothing_when_a_file_is_skipped(hdf5_dir, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["--input", str(hdf5_dir), "--output", str(out), "--name", "s", "--strict"]) == 1
    assert "--strict: episodes were skipped, so nothing was written" in capsys.readouterr().out
    assert not out.exists() or os.listdir(out) == []


def test_strict_writes_nothing_when_an_episode_fails_validation(tmp_path):
    folder = tmp_path / "in"
    folder.mkdir()
    write_hdf5(folder / "a.hdf5", tiny_episode(3, 0, 3, "a"))
    nan = tiny_episode(3, 1, 3, "b")
    nan["action"][1, 0] = np.inf  # the schema agrees: only loading the episode finds it
    write_hdf5(folder / "b.hdf5", nan)
    report = convert_folder(str(folder), str(tmp_path / "out"), "v", progress=False, strict=True)
    assert report.dataset_dir is None and report.strict_refused and report.converted == []
    assert [os.path.basename(p) for p, _ in report.skipped] == ["b.hdf5"]
    assert os.listdir(tmp_path / "out") == []  # staging removed too


def test_stale_staging_of_killed_conversions_is_removed(hdf5_dir, tmp_path):
    import subprocess

    out = tmp_path / "out"
    out.mkdir()
    dead = subprocess.Popen(["true"])
    dead.wait()
    stale = out / f".clean-1.0.0.staging-{dead.pid}-k1ll3d"
    (stale / "clean" / "1.0.0").mkdir(parents=True)
    running = out / f".clean-1.0.0.staging-{os.getpid()}-al1ve"  # a conversion still running
    running.mkdir()
    other = out / f".other-1.0.0.staging-{dead.pid}-x"  # another dataset's: not this run's business
    other.mkdir()
    unrelated = out / ".clean-notes"
    unrelated.mkdir()
    assert main(["--input", str(hdf5_dir), "--output", str(out), "--name", "clean"]) == 0
    assert sorted(os.listdir(out)) == sorted(["clean", running.name, other.name, unrelated.name])


def test_an_input_folder_without_episodes_says_where_they_are(tmp_path, capsys):
    inner = tmp_path / "session" / "episodes"
    inner.mkdir(parents=True)
    write_hdf5(inner / "episode_0.hdf5", tiny_episode(3, 0, 3, "e0"))
    assert main(["--input", str(tmp_path / "session"), "--output", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert f"holds no *.hdf5 or *.h5 files; folders below it that do: ['{inner}']" in err


# --calibration: a depth camera 1 m above the table looking down (OpenCV axes), raw uint16 millimetres, and a
# self-filter of a one-joint "robot": a 10 cm cube standing on the table, slid along x by the state's first value.
ROBOT_MJCF = """<mujoco><worldbody><body name="robot"><joint name="slide" type="slide" axis="1 0 0"/>
<geom type="box" size="0.05 0.05 0.05" pos="0 0 0.05"/></body></worldbody></mujoco>"""
DEPTH_SIZE = (24, 30)


def _calibration(tmp_path, **camera_changes):
    import json

    (tmp_path / "robot.xml").write_text(ROBOT_MJCF)
    camera = {"width": DEPTH_SIZE[1], "height": DEPTH_SIZE[0], "fx": 25.0, "fy": 25.0, "cx": 14.5, "cy": 11.5,
              "distortion": {"model": "brown_conrady", "coeffs": [0.02, -0.01, 0.0005, 0.0005, 0.0]},
              "depth_scale": 0.001, "min_depth": 0.2, "max_depth": 2.0, "convention": "opencv",
              "extrinsics": [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 1], [0, 0, 0, 1]], **camera_changes}
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps({"cameras": {"top": camera}, "self_filter": {
        "model": "robot.xml", "bodies": ["robot"], "joints": [{"joint": "slide", "state_index": 0}],
        "state_dim": 4, "margin": 0.01}}))
    return path


def _write_depth_episode(path, slides, depth_dtype=np.uint16, depth_value=1000):
    episode = tiny_episode(len(slides), 7, 0, "depth")
    episode["state"][:, 0] = slides
    write_hdf5(path, episode)
    with h5py.File(path, "a") as root:
        root["observations/depth/top"] = np.full((len(slides), *DEPTH_SIZE), depth_value, depth_dtype)
    return episode


CROP = ["--crop-low", "-0.5", "-0.5", "-0.01", "--crop-high", "0.5", "0.5", "0.3"]


def test_calibration_makes_each_steps_cloud_from_raw_depth_and_the_robots_state(tmp_path, capsys):
    import json
    import zlib

    import tensorflow_datasets as tfds

    from pointvla_jax.core.depth_pipeline import DepthPipeline

    folder = tmp_path / "in"
    folder.mkdir()
    calibration = _calibration(tmp_path)
    slides = np.array([-0.2, 0.0, 0.25], np.float32)
    _write_depth_episode(folder / "episode_0.hdf5", slides)
    status = main(["--input", str(folder), "--output", str(tmp_path / "out"), "--name", "rgbd",
                   "--calibration", str(calibration), "--num-points", "64", *CROP])
    assert status == 0, capsys.readouterr()
    dataset = tmp_path / "out" / "rgbd" / "1.0.0"
    record = json.loads((dataset / "depth_pipeline.json").read_text())
    pipeline = DepthPipeline.from_json(record)
    assert pipeline.num_points == 64 and pipeline.self_filter.state_dim == 4
    steps = list(next(iter(tfds.builder_from_directory(str(dataset)).as_dataset(split="train")))["steps"])
    frame = np.full(DEPTH_SIZE, 1000, np.uint16)
    for t, step in enumerate(steps):
        cloud = step["observation"]["point_cloud"].numpy()
        state = step["observation"]["state"].numpy()
        expected, mask = pipeline({"top": frame}, joint_state=state, seed=(zlib.crc32(str(folder / "episode_0.hdf5")
                                                                                       .encode()), t))
        np.testing.assert_array_equal(cloud, expected[mask])
        # The table plane, without the robot's footprint at this step's slide (its base stands on the table).
        assert np.allclose(cloud[:, 2], 0.0, atol=1e-5)
        near = (np.abs(cloud[:, 0] - slides[t]) < 0.05) & (np.abs(cloud[:, 1]) < 0.05)
        assert not near.any()
    full = pipeline.replace(self_filter=None).fused_cloud({"top": frame})
    assert ((np.abs(full[:, 0] - slides[0]) < 0.05) & (np.abs(full[:, 1]) < 0.05)).any()
    # A policy trained on the dataset carries its depth cameras and self-filter into policy.json.
    from configs.tiny import get_config
    from pointvla_jax.policy.export import depth_description, spec_from_config

    config = get_config()
    config.data.datasets.main.path = str(dataset)
    assert spec_from_config(config, True).point_cloud.depth == depth_description(pipeline)
    assert spec_from_config(config, False).point_cloud is None


def test_calibration_faults_are_one_line_before_reading_or_name_the_episode(tmp_path, capsys):
    folder = tmp_path / "in"
    folder.mkdir()
    calibration = _calibration(tmp_path)
    # Every raw value 1000 read as metres (a float frame) lies beyond max_depth: the scale question.
    _write_depth_episode(folder / "metres.hdf5", [0.0, 0.1], np.float32, 1000.0)
    _write_depth_episode(folder / "good.hdf5", [0.0, 0.1])
    status = main(["--input", str(folder), "--output", str(tmp_path / "out"), "--calibration", str(calibration),
                   "--num-points", "16", *CROP])
    out = capsys.readouterr().out
    assert status == 0 and "SKIPPED metres.hdf5: EpisodeError" in out and "is the depth in millimetres?" in out
    for argv, message in (
            (["--calibration", str(calibration)], "--calibration needs the workspace box"),
            (["--calibration", str(tmp_path / "none.json"), *CROP],
             "--calibration: calibration file .* does not exist"),
            (["--calibration", str(calibration), "--depth-cameras", "side", *CROP], r"no camera\(s\) \['side'\]"),
            (["--calibration", str(calibration), "--num-points", "0", *CROP], "--num-points: must be >= 1"),
            (CROP, "--crop-low, --crop-high: only with --calibration")):
        with pytest.raises(SystemExit) as exit_info:
            main(["--input", str(folder), "--output", str(tmp_path / "refused"), *argv])
        assert exit_info.value.code == 2
        assert re.search(message, capsys.readouterr().err)
        assert not (tmp_path / "refused").exists()
