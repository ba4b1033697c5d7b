"""LeRobot (v3.0, v2.1) → RLDS: frame for frame against independently decoded fixtures; bad episodes and flags."""

import os

import numpy as np
import pytest
from lerobot_fixture import IMAGE_KEY, LENGTHS, POINTS_KEY, TASKS, VIDEO_KEY, decode_all_frames, write_lerobot_dataset

from pointvla_jax.data.convert_lerobot import main

CAMERAS = [f"--camera={VIDEO_KEY}=top", f"--camera={IMAGE_KEY}=wrist"]


@pytest.fixture(scope="module")
def lerobot_root(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("lerobot") / "aloha_v3")
    return root, write_lerobot_dataset(root)


def read_rlds(directory):
    import tensorflow_datasets as tfds

    builder = tfds.builder_from_directory(directory)
    return [list(episode["steps"].as_numpy_iterator()) for episode in builder.as_dataset(split="train")]


def video_frames_v3(root):
    """Each episode's frames of the mp4s, by frame order alone (episodes 0, 1 share file-000)."""
    first = decode_all_frames(os.path.join(root, "videos", VIDEO_KEY, "chunk-000", "file-000.mp4"))
    second = decode_all_frames(os.path.join(root, "videos", VIDEO_KEY, "chunk-000", "file-001.mp4"))
    return [first[: LENGTHS[0]], first[LENGTHS[0]:], second]


def check_episodes(steps_per_episode, sources, frames_per_episode):
    assert [len(steps) for steps in steps_per_episode] == list(LENGTHS)
    for index, steps in enumerate(steps_per_episode):
        source, frames = sources[index], frames_per_episode[index]
        assert len(frames) == LENGTHS[index]
        for t, step in enumerate(steps):
            observation = step["observation"]
            np.testing.assert_array_equal(observation["image_top"], frames[t])
            np.testing.assert_array_equal(observation["image_wrist"], source["image"][t])  # PNG: lossless
            np.testing.assert_array_equal(observation["state"], source["state"][t])
            np.testing.assert_array_equal(step["action"], source["action"][t])
            np.testing.assert_array_equal(observation["point_cloud"], source["points"][t])
            assert step["language_instruction"].decode() == TASKS[source["task_index"][t]]
            assert step["is_first"] == (t == 0) and step["is_last"] == (t == LENGTHS[index] - 1)
        # The frames are distinct, so a frame picked one off would have failed above.
        assert all(np.abs(frames[t].astype(int) - frames[t + 1]).mean() > 5 for t in range(len(frames) - 1))


def test_v3_dataset_imports_frame_for_frame(lerobot_root, tmp_path, capsys):
    root, sources = lerobot_root
    status = main(["--input", root, "--output", str(tmp_path), "--name", "aloha", *CAMERAS,
                   "--point_cloud", POINTS_KEY])
    out = capsys.readouterr().out
    assert status == 0, out
    assert "converted 3 episode(s), skipped 0" in out
    assert "schema: cameras ['top', 'wrist'] 64x64, state 6, action 6, point_dim 3" in out
    check_episodes(read_rlds(str(tmp_path / "aloha" / "1.0.0")), sources, video_frames_v3(root))


def test_v21_dataset_imports_frame_for_frame(tmp_path):
    root = str(tmp_path / "aloha_v21")
    sources = write_lerobot_dataset(root, version="v2.1")
    assert main(["--input", root, "--output", str(tmp_path / "out"), *CAMERAS, "--point_cloud", POINTS_KEY]) == 0
    frames = [decode_all_frames(os.path.join(root, "videos", "chunk-000", VIDEO_KEY, f"episode_{i:06d}.mp4"))
              for i in range(len(LENGTHS))]
    check_episodes(read_rlds(str(tmp_path / "out" / "aloha_v21" / "1.0.0")), sources, frames)


def test_default_cameras_and_a_2d_dataset(lerobot_root, tmp_path):
    import tensorflow_datasets as tfds

    root, _ = lerobot_root
    assert main(["--input", root, "--output", str(tmp_path), "--name", "flat"]) == 0
    observation = tfds.builder_from_directory(str(tmp_path / "flat" / "1.0.0")).info.features["steps"]["observation"]
    assert sorted(observation.keys()) == ["image_cam_high", "image_cam_wrist", "state"]


def test_frames_outside_the_tolerance_skip_the_episode_and_strict_writes_nothing(tmp_path, capsys):
    root = str(tmp_path / "shifted")
    write_lerobot_dataset(root, timestamp_shift={1: 0.5 / 10})  # half a frame late
    args = ["--input", root, "--output", str(tmp_path / "out"), *CAMERAS]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "converted 2 episode(s), skipped 1" in out
    assert "SKIPPED episode_000001: LeRobotFormatError" in out and "has no video frame within 0.0001 s" in out
    assert main(args + ["--name", "strict", "--strict"]) == 1
    assert "nothing was written" in capsys.readouterr().out
    assert sorted(os.listdir(tmp_path / "out")) == ["shifted"]


def test_a_missing_video_file_is_reported_for_its_episodes(lerobot_root, tmp_path, capsys):
    import shutil

    root = str(tmp_path / "copy")
    shutil.copytree(lerobot_root[0], root)
    os.remove(os.path.join(root, "videos", VIDEO_KEY, "chunk-000", "file-001.mp4"))
    assert main(["--input", root, "--output", str(tmp_path / "out"), *CAMERAS]) == 0
    out = capsys.readouterr().out
    assert "converted 2 episode(s), skipped 1" in out and "SKIPPED episode_000002" in out and "is missing" in out


@pytest.mark.parametrize("flags, message", [
    (["--state", "observation.qpos"], "--state observation.qpos: not a feature of"),
    (["--camera", "observation.images.left=left"], "--camera observation.images.left: not an image/video feature"),
    (["--camera", "observation.images.cam_high"], "expected LEROBOT_KEY=CAMERA"),
    (["--point_cloud", "action"], "--point_cloud action: expected an (N, 3|6) feature"),
])
def test_flags_naming_features_the_dataset_lacks_are_errors(lerobot_root, tmp_path, capsys, flags, message):
    assert main(["--input", lerobot_root[0], "--output", str(tmp_path), *flags]) == 2
    err = capsys.readouterr().err
    assert message in err
    if flags[0] == "--state":
        assert "'observation.state'" in err  # and the features it has
    assert os.listdir(tmp_path) == []


def test_input_that_is_not_a_lerobot_root_says_where_one_is(lerobot_root, capsys):
    parent = os.path.dirname(lerobot_root[0])
    assert main(["--input", parent, "--output", parent + "_out"]) == 2
    err = capsys.readouterr().err
    assert "is not a LeRobot dataset root (no meta/info.json); datasets below it:" in err
    assert lerobot_root[0] in err


def test_cameras_of_different_sizes_need_image_size(tmp_path, capsys):
    import tensorflow_datasets as tfds

    from pointvla_jax.data.lerobot import resize_frames

    root = str(tmp_path / "sizes")
    sources = write_lerobot_dataset(root, wrist_size=(32, 48))
    args = ["--input", root, "--output", str(tmp_path / "out"), *CAMERAS]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "cameras of different sizes {'top': (64, 64), 'wrist': (32, 48)}" in err and "--image_size H W" in err
    assert main(args + ["--image_size", "32", "48"]) == 0
    directory = str(tmp_path / "out" / "sizes" / "1.0.0")
    steps = read_rlds(directory)
    top = resize_frames(video_frames_v3(root)[1], (32, 48))
    np.testing.assert_array_equal(steps[1][2]["observation"]["image_top"], top[2])
    np.testing.assert_array_equal(steps[1][2]["observation"]["image_wrist"], sources[1]["image"][2])  # kept as is
    observation = tfds.builder_from_directory(directory).info.features["steps"]["observation"]
    assert observation["image_top"].shape == (32, 48, 3)
