"""LeRobot depth maps (lerobot 0.6.1): a dataset lerobot itself wrote, and one written by hand, read raw.

tests/fixtures/lerobot_depth/ was written by lerobot 0.6.1 (tests/fixtures/make_lerobot_depth.py; its
expected.npz holds what lerobot was given and what lerobot's own reader returns). The hand-written
dataset (lerobot_fixture.add_depth) uses a quantizer other than lerobot's default and spreads episodes
over two files, and is broken on purpose for the error cases.
"""

import json
import math
import os
import re
import shutil

import numpy as np
import pytest
from lerobot_fixture import (
    DEPTH_IMAGE_KEY,
    DEPTH_QUANTIZER,
    DEPTH_VIDEO_KEY,
    IMAGE_KEY,
    LENGTHS,
    SIZE,
    VIDEO_KEY,
    add_depth,
    write_lerobot_dataset,
)

from pointvla_jax.data.convert_lerobot import main
from pointvla_jax.data.lerobot import (
    DEPTH_QMAX,
    DepthQuantizer,
    KeyMapping,
    LeRobotFormatError,
    LeRobotReader,
    decode_video_frames,
)

FIXTURE = os.path.join(os.path.dirname(__file__), "fixtures", "lerobot_depth")
VIDEO_MM, VIDEO_M = "observation.images.top_depth", "observation.images.wrist_depth"
IMAGE_MM, IMAGE_M = "observation.images.side_depth", "observation.images.left_depth"
IMAGE_MM_OFFSET, IMAGE_M_OFFSET = 7, 0.5  # make_lerobot_depth.py: the depth images are the videos' sources + these


@pytest.fixture(scope="module")
def expected():
    with np.load(os.path.join(FIXTURE, "expected.npz")) as data:
        return dict(data)


@pytest.fixture(scope="module")
def lerobot_episodes():
    reader = LeRobotReader(FIXTURE)
    return reader, [reader.read_episode(e, reader.default_mapping()) for e in reader.episodes]


def quantizer(expected, name):
    depth_min, depth_max, shift, use_log = expected[f"quantizer/{name}"]
    return DepthQuantizer(float(depth_min), float(depth_max), float(shift), bool(use_log))


# The dataset lerobot 0.6.1 wrote.

def test_lerobot_metadata_depth_maps_are_not_cameras():
    reader = LeRobotReader(FIXTURE)
    assert reader.image_keys == ["observation.images.top"]
    assert reader.depth_keys == [VIDEO_MM, VIDEO_M, IMAGE_MM, IMAGE_M]
    mapping = reader.default_mapping()
    assert mapping.cameras == (("observation.images.top", "top"),)
    assert dict(mapping.depth) == {VIDEO_MM: "top_depth", VIDEO_M: "wrist_depth", IMAGE_MM: "side_depth",
                                   IMAGE_M: "left_depth"}
    features = {key: reader.depth_feature(key) for key in reader.depth_keys}
    assert {k: (f.storage, f.unit, f.image_size, f.dtype) for k, f in features.items()} == {
        VIDEO_MM: ("video", "mm", (24, 32), np.uint16), VIDEO_M: ("video", "m", (24, 32), np.float32),
        IMAGE_MM: ("image", "mm", (24, 32), np.uint16), IMAGE_M: ("image", "m", (24, 32), np.float32)}
    assert features[VIDEO_MM].quantizer == DepthQuantizer(0.01, 10.0, 3.5, True)  # lerobot's default encoder
    assert reader.spec(mapping, "d").cameras == ("top",)


def test_lerobot_depth_reads_as_lerobot_reads_it(lerobot_episodes, expected):
    reader, episodes = lerobot_episodes
    for index, episode in enumerate(episodes):
        depth = episode["depth"]
        assert episode["depth_unit"] == {"top_depth": "mm", "wrist_depth": "m", "side_depth": "mm",
                                         "left_depth": "m"}
        assert {k: (v.shape, v.dtype) for k, v in depth.items()} == {
            "top_depth": ((4, 24, 32), np.uint16), "wrist_depth": ((4, 24, 32), np.float32),
            "side_depth": ((4, 24, 32), np.uint16), "left_depth": ((4, 24, 32), np.float32)}
        # Videos: lerobot's own reader's values; mm exactly, metres within 1 µm (one float32 ulp of depth + shift,
        # before the shift is taken off: lerobot's float32 exp is SLEEF's, ours float64's rounded).
        np.testing.assert_array_equal(depth["top_depth"], expected[f"ep{index}/{VIDEO_MM}"])
        np.testing.assert_allclose(depth["wrist_depth"], expected[f"ep{index}/{VIDEO_M}"], rtol=0, atol=1e-6)
        # Images: raw TIFFs, exactly what lerobot was given.
        source_mm, source_m = expected[f"source/ep{index}/{VIDEO_MM}"], expected[f"source/ep{index}/{VIDEO_M}"]
        np.testing.assert_array_equal(depth["side_depth"], source_mm + np.uint16(IMAGE_MM_OFFSET))
        np.testing.assert_array_equal(depth["left_depth"], source_m + np.float32(IMAGE_M_OFFSET))
        # The rest of the episode as before.
        np.testing.assert_array_equal(episode["images"]["top"], expected[f"ep{index}/observation.images.top"])
        np.testing.assert_array_equal(episode["state"], expected[f"source/ep{index}/observation.state"])
        np.testing.assert_array_equal(episode["action"], expected[f"source/ep{index}/action"])
        assert episode["language_instruction"] == list(expected[f"ep{index}/task"])


def test_lerobot_depth_video_is_the_recorded_depth_within_half_a_code(lerobot_episodes, expected):
    """The measured loss of lerobot's 12-bit log video: within half a code step (+ 0.5 mm of rounding) in range;
    0 (invalid) comes back as depth_min (10 mm), beyond depth_max as depth_max (10 m)."""
    _, episodes = lerobot_episodes
    step = (math.log(10.0 + 3.5) - math.log(0.01 + 3.5)) / DEPTH_QMAX  # log step; depth step ≈ (d + shift)·step
    for index, episode in enumerate(episodes):
        for camera, key, to_m in (("top_depth", VIDEO_MM, 1e-3), ("wrist_depth", VIDEO_M, 1.0)):
            source = expected[f"source/ep{index}/{key}"].astype(np.float64) * to_m
            read = episode["depth"][camera].astype(np.float64) * to_m
            valid = (source >= 0.01) & (source <= 10.0)
            bound = (source + 3.5) * step / 2 + (0.5e-3 if to_m != 1.0 else 1e-6)
            assert np.all(np.abs(read - source)[valid] <= bound[valid]), camera
            assert np.abs(read - source)[valid].max() < 1.2e-3  # ≤ 1.2 mm up to 3.3 m here
            np.testing.assert_allclose(read[source == 0], 0.01, atol=1e-6)
            np.testing.assert_allclose(read[source > 10.0], 10.0, atol=1e-6)
            assert (source == 0).any() and (source > 10.0).any()


@pytest.mark.parametrize("name", ["default", "linear", "log_custom"])
def test_dequantization_tables_match_lerobots(expected, name):
    table_m = expected[f"lut_m/{name}"]
    ours = quantizer(expected, name)
    np.testing.assert_allclose(ours.table("m"), table_m, rtol=0, atol=1e-6)  # one float32 ulp of depth + shift
    assert np.count_nonzero(ours.table("m") != table_m) < 64
    # lerobot's mm output is its metres · 1000, rounded (make_lerobot_depth.py checks this): equal for every code.
    np.testing.assert_array_equal(ours.table("mm"), np.rint(table_m * np.float32(1000)).astype(np.uint16))
    codes = np.array([[0, 1], [2048, DEPTH_QMAX]], np.uint16)
    np.testing.assert_array_equal(ours.dequantize(codes, "mm"), ours.table("mm")[codes])
    with pytest.raises(LeRobotFormatError, match="not 12-bit"):
        ours.dequantize(np.array([4096]), "mm")


def test_the_converter_reads_depth_when_asked(tmp_path, capsys):
    status = main(["--input", FIXTURE, "--output", str(tmp_path), "--name", "d", "--depth", "all"])
    out = capsys.readouterr().out
    assert status == 0, out
    assert "converted 2 episode(s), skipped 0" in out and "schema: cameras ['top'] 24x32" in out


# A dataset written by hand: another quantizer, episodes sharing files, and what goes wrong.

@pytest.fixture(scope="module")
def depth_root(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("lerobot_depth") / "aloha_depth")
    episodes = write_lerobot_dataset(root)
    return root, add_depth(root, episodes)


def mapping(depth=((DEPTH_VIDEO_KEY, "high_depth"), (DEPTH_IMAGE_KEY, "wrist_depth"))):
    return KeyMapping(cameras=((VIDEO_KEY, "top"), (IMAGE_KEY, "wrist")), state="observation.state",
                      action="action", depth=depth)


def test_hand_written_depth_reads_raw(depth_root):
    root, depth = depth_root
    reader = LeRobotReader(root)
    assert reader.depth_feature(DEPTH_VIDEO_KEY).quantizer == DepthQuantizer(**DEPTH_QUANTIZER)
    assert dict(reader.default_mapping().depth) == {DEPTH_VIDEO_KEY: "cam_high_depth",
                                                    DEPTH_IMAGE_KEY: "cam_wrist_depth"}
    step_mm = (DEPTH_QUANTIZER["depth_max"] - DEPTH_QUANTIZER["depth_min"]) * 1000 / DEPTH_QMAX
    for index, episode in enumerate(reader.episodes):
        read = reader.read_episode(episode, mapping())
        assert read["depth_unit"] == {"high_depth": "mm", "wrist_depth": "m"}
        video, image = read["depth"]["high_depth"], read["depth"]["wrist_depth"]
        assert video.shape == image.shape == (LENGTHS[index], *SIZE)
        assert video.dtype == np.uint16 and image.dtype == np.float32
        np.testing.assert_array_equal(image, depth[index]["m"])  # raw TIFF: lossless
        # The video: exactly the codes written (episodes 0 and 1 share file-000), dequantized linearly.
        path, start = reader._video(episode, DEPTH_VIDEO_KEY)
        codes = decode_video_frames(path, start + np.arange(LENGTHS[index]) / 10, 1e-4, "t", pix_fmt="gray12le")
        np.testing.assert_array_equal(codes, depth[index]["codes"])
        exact = (DEPTH_QUANTIZER["depth_min"] * 1000 + codes.astype(np.float64) * step_mm)
        assert np.abs(video - exact).max() <= 0.5 + 1e-3
        source = depth[index]["mm"].astype(np.float64)
        valid = (source >= 200) & (source <= 4000)
        assert np.abs(video - source)[valid].max() <= step_mm / 2 + 0.5
        assert set(np.unique(video[source == 0])) == {200} and set(np.unique(video[source > 4000])) == {4000}
        # read_depth alone reads the same.
        alone, unit = reader.read_depth(episode, DEPTH_VIDEO_KEY)
        assert unit == "mm"
        np.testing.assert_array_equal(alone, video)


def test_without_depth_nothing_changes(tmp_path):
    root = str(tmp_path / "plain")
    write_lerobot_dataset(root)
    reader = LeRobotReader(root)
    assert reader.depth_keys == [] and reader.default_mapping().depth == ()
    read = reader.read_episode(reader.episodes[0], mapping(depth=()))
    assert "depth" not in read and "depth_unit" not in read


def broken(depth_root, tmp_path, feature=None, info=None, tiff=None):
    """A copy of the hand-written dataset with DEPTH_*_KEY's info.json entry or first TIFF replaced."""
    root = str(tmp_path / "broken")
    shutil.copytree(depth_root[0], root)
    path = os.path.join(root, "meta", "info.json")
    with open(path) as handle:
        meta = json.load(handle)
    for key, change in (feature or {}).items():
        meta["features"][key].update(change)
    for key, change in (info or {}).items():
        meta["features"][key]["info"].update(change)
    with open(path, "w") as handle:
        json.dump(meta, handle)
    if tiff is not None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        data = os.path.join(root, "data", "chunk-000", "file-000.parquet")
        table = pq.read_table(data)
        column = table.column(DEPTH_IMAGE_KEY).to_pylist()
        column[0] = {"bytes": tiff, "path": None}
        index = table.column_names.index(DEPTH_IMAGE_KEY)
        table = table.set_column(index, DEPTH_IMAGE_KEY, pa.array(column, table.schema.field(index).type))
        pq.write_table(table, data)
    return LeRobotReader(root)


def png_bytes(array):
    import io

    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format="PNG")
    return buffer.getvalue()


def tiff_bytes(array):
    from lerobot_fixture import tiff

    return tiff(array)


@pytest.mark.parametrize("feature, info, message", [
    ({DEPTH_VIDEO_KEY: {"shape": [*SIZE, 3]}}, None, r"shape \[64, 64, 3\]; a depth map has one channel"),
    ({DEPTH_IMAGE_KEY: {"dtype": "float32"}}, None, "dtype 'float32'; a depth map is stored as"),
    (None, {DEPTH_VIDEO_KEY: {"depth_unit": "cm"}}, "depth_unit 'cm'"),
    (None, {DEPTH_VIDEO_KEY: {"video.depth_max": 0.1}}, "video.depth_max 0.1 is not above video.depth_min 0.2"),
    (None, {DEPTH_VIDEO_KEY: {"video.use_log": True, "video.shift": -1.0}}, "needs depth_min \\+ shift > 0"),
    (None, {DEPTH_VIDEO_KEY: {"video.depth_min": "near"}}, "video.depth_min 'near' is not a number"),
])
def test_a_depth_feature_this_reader_cannot_read_is_named(depth_root, tmp_path, feature, info, message):
    reader = broken(depth_root, tmp_path, feature=feature, info=info)
    with pytest.raises(LeRobotFormatError, match=message):
        reader.check_mapping(mapping())


@pytest.mark.parametrize("frame, message", [
    (np.zeros((*SIZE, 3), np.uint8), "a RGB image of shape .*; a depth map is one uint16 or float32 channel"),
    (np.zeros((32, 32), np.float32), r"frames of shapes \[\(32, 32\), \(64, 64\)\]"),
    (np.zeros(SIZE, np.uint16), "frames of dtypes"),
])
def test_bad_depth_frames_are_refused_naming_the_episode(depth_root, tmp_path, frame, message):
    data = png_bytes(frame) if frame.ndim == 3 else tiff_bytes(frame)
    reader = broken(depth_root, tmp_path, tiff=data)
    with pytest.raises(LeRobotFormatError, match=message) as error:
        reader.read_episode(reader.episodes[0], mapping())
    assert "episode_000000" in str(error.value) and DEPTH_IMAGE_KEY in str(error.value)


def test_depth_frames_of_another_size_than_the_feature_are_refused(depth_root, tmp_path):
    reader = broken(depth_root, tmp_path, feature={DEPTH_IMAGE_KEY: {"shape": [32, 32, 1]}})
    with pytest.raises(LeRobotFormatError, match=r"depth frames of shape \(5, 64, 64\), expected \(5, 32, 32\)"):
        reader.read_episode(reader.episodes[0], mapping())


def test_depth_of_a_dtype_other_than_its_unit_is_refused(depth_root, tmp_path):
    reader = broken(depth_root, tmp_path, info={DEPTH_IMAGE_KEY: {"depth_unit": "mm"}})
    with pytest.raises(LeRobotFormatError, match="depth_unit 'mm' is read as uint16, the frames are float32"):
        reader.read_episode(reader.episodes[0], mapping())


def test_a_depth_video_short_of_frames_is_refused(tmp_path):
    root = str(tmp_path / "short")
    add_depth(root, write_lerobot_dataset(root), video_frames={2: LENGTHS[2] - 1})
    reader = LeRobotReader(root)
    reader.read_episode(reader.episodes[0], mapping())
    with pytest.raises(LeRobotFormatError, match=f"{DEPTH_VIDEO_KEY}: frame 3 .* has no video frame within"):
        reader.read_episode(reader.episodes[2], mapping())


def test_depth_mapping_errors(depth_root, capsys, tmp_path):
    reader = LeRobotReader(depth_root[0])
    with pytest.raises(LeRobotFormatError, match="a depth map, not an RGB camera; read it as depth"):
        reader.check_mapping(KeyMapping(cameras=((DEPTH_VIDEO_KEY, "d"),)))
    with pytest.raises(LeRobotFormatError, match=f"--depth {IMAGE_KEY}: not a depth-map feature"):
        reader.check_mapping(mapping(depth=((IMAGE_KEY, "d"),)))
    with pytest.raises(LeRobotFormatError, match="each name once"):
        reader.check_mapping(mapping(depth=((DEPTH_VIDEO_KEY, "d"), (DEPTH_IMAGE_KEY, "d"))))
    status = main(["--input", depth_root[0], "--output", str(tmp_path), "--name", "x", "--depth", "nonsense"])
    assert status == 2 and "--depth 'nonsense': expected LEROBOT_KEY=CAMERA" in capsys.readouterr().err


# --calibration: the lerobot-written depth maps through the depth pipeline. Two depth cameras 1.5 m above the
# table looking down (OpenCV axes), half a metre apart along x: "overhead" reads the millimetre video, "wrist"
# the metre video; the self-filter's one-joint "robot" (a 10 cm cube on the table) slides along x by state[0].
ROBOT_MJCF = """<mujoco><worldbody><body name="robot"><joint name="slide" type="slide" axis="1 0 0"/>
<geom type="box" size="0.05 0.05 0.05" pos="0 0 0.05"/></body></worldbody></mujoco>"""
HEIGHT_M = 1.5
DEPTH_FLAGS = ["--depth", f"{VIDEO_MM}=overhead", "--depth", f"{VIDEO_M}=wrist"]
CROP = ["--crop-low", "-2", "-2", "-2", "--crop-high", "2", "2", "2"]


def _calibration(tmp_path, overhead=None, state_dim=14):
    def camera(x, **changes):
        return {"width": 32, "height": 24, "fx": 30.0, "fy": 30.0, "cx": 15.5, "cy": 11.5,
                "distortion": {"model": "brown_conrady", "coeffs": [0.02, -0.01, 0.0005, 0.0005, 0.0]},
                "depth_scale": 0.001, "min_depth": 0.2, "max_depth": 5.0, "convention": "opencv",
                "extrinsics": [[1, 0, 0, x], [0, -1, 0, 0], [0, 0, -1, HEIGHT_M], [0, 0, 0, 1]], **changes}

    (tmp_path / "robot.xml").write_text(ROBOT_MJCF)
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps({
        "cameras": {"overhead": camera(0.0, **(overhead or {})), "wrist": camera(0.5, depth_scale=1.0)},
        "self_filter": {"model": "robot.xml", "bodies": ["robot"], "joints": [{"joint": "slide", "state_index": 0}],
                        "state_dim": state_dim, "margin": 0.01}}))
    return path


def test_calibration_makes_the_clouds_of_lerobots_depth_maps(tmp_path, capsys, lerobot_episodes):
    import zlib

    import tensorflow_datasets as tfds

    from pointvla_jax.core.depth_pipeline import DepthPipeline

    calibration = _calibration(tmp_path)
    status = main(["--input", FIXTURE, "--output", str(tmp_path / "out"), "--name", "rgbd", *DEPTH_FLAGS,
                   "--calibration", str(calibration), "--num-points", "64", *CROP])
    captured = capsys.readouterr()
    assert status == 0, captured
    assert "converted 2 episode(s), skipped 0" in captured.out and "warning" not in captured.err
    dataset = tmp_path / "out" / "rgbd" / "1.0.0"
    pipeline = DepthPipeline.from_json(json.loads((dataset / "depth_pipeline.json").read_text()))
    assert pipeline.camera_names == ("overhead", "wrist") and pipeline.num_points == 64
    reader, episodes = lerobot_episodes
    stored = list(tfds.builder_from_directory(str(dataset)).as_dataset(split="train"))
    assert len(stored) == len(episodes) == 2
    for example, episode in zip(stored, episodes):
        depth = {"overhead": episode["depth"]["top_depth"], "wrist": episode["depth"]["wrist_depth"]}
        assert depth["overhead"].dtype == np.uint16 and depth["wrist"].dtype == np.float32
        seed = zlib.crc32(episode["file_path"].encode())
        for t, step in enumerate(example["steps"]):
            cloud = step["observation"]["point_cloud"].numpy()
            expected_points, mask = pipeline({c: d[t] for c, d in depth.items()}, joint_state=episode["state"][t],
                                             seed=(seed, t))
            np.testing.assert_array_equal(cloud, expected_points[mask])
            # min_depth 0.2 m and max_depth 5 m drop the video's invalid pixels (stored as 10 mm) and the
            # clamped 10 m ones: every point lies 0.2..5 m below the cameras.
            assert cloud[:, 2].max() <= HEIGHT_M - 0.2 + 1e-5 and cloud[:, 2].min() >= HEIGHT_M - 5.0 - 1e-5


def test_lerobot_millimetres_need_a_depth_scale_of_a_millimetre_and_the_cameras_must_match(tmp_path, capsys):
    refused = tmp_path / "refused"
    for overhead, flags, message in (
            ({"depth_scale": 0.00025}, DEPTH_FLAGS,
             rf"--depth {VIDEO_MM}=overhead: lerobot stores this depth map in millimetres \(depth_unit 'mm'\), "
             r"but calibration camera 'overhead' has depth_scale 0.00025"),
            (None, [], r"--calibration makes clouds from depth maps: name one for each of its cameras "
                       r"\['overhead', 'wrist'\]"),
            (None, ["--depth", f"{VIDEO_MM}=top"],
             r"--depth cameras \['top'\] do not match the calibration's cameras \['overhead', 'wrist'\]: "
             r"missing \['overhead', 'wrist'\], not in the calibration \['top'\]"),
            (None, ["--depth", "all"], "do not match the calibration's cameras"),
            ({"width": 30, "cx": 14.5}, DEPTH_FLAGS, "the depth map is 24x32 .*, calibration camera 'overhead' 24x30"),
            (None, [*DEPTH_FLAGS, "--point_cloud", "observation.points"], "--point_cloud .* and --calibration")):
        status = main(["--input", FIXTURE, "--output", str(refused), *flags,
                       "--calibration", str(_calibration(tmp_path, overhead)), *CROP])
        err = capsys.readouterr().err
        assert status == 2 and re.search(message, err), err
        assert len(err.strip().splitlines()) == 1
    status = main(["--input", FIXTURE, "--output", str(refused), *DEPTH_FLAGS,
                   "--calibration", str(_calibration(tmp_path, state_dim=7)), *CROP])
    assert status == 2 and "the self-filter reads a joint state of 7 values" in capsys.readouterr().err
    # Float ("m") depth is metres whatever the depth_scale: "wrist" (depth_scale 1.0) passes, and so would 0.001.
    assert not refused.exists()


def test_a_range_that_keeps_the_videos_clamped_pixels_is_warned_about(tmp_path, capsys, lerobot_episodes):
    from pointvla_jax.core.depth_pipeline import pipeline_from_calibration

    calibration = _calibration(tmp_path, {"min_depth": 0.0, "max_depth": 10.0})
    status = main(["--input", FIXTURE, "--output", str(tmp_path / "out"), "--name", "w", *DEPTH_FLAGS,
                   "--calibration", str(calibration), "--num-points", "16", *CROP])
    err = capsys.readouterr().err
    assert status == 0
    warnings = [line for line in err.splitlines() if line.startswith("warning: ")]
    assert len(warnings) == 2, err
    assert "min_depth 0 m <= the depth video's depth_min 0.01 m" in warnings[0]
    assert "max_depth 10 m >= the depth video's depth_max 10 m" in warnings[1]
    # What it warns about: the invalid (0) pixels come back as 10 mm and become points 1 cm below the camera.
    pipeline = pipeline_from_calibration(str(calibration), [-2, -2, -2], [2, 2, 2], 16)
    _, episodes = lerobot_episodes
    frame = episodes[0]["depth"]["top_depth"][0]
    assert (frame == 10).any()
    near = pipeline.replace(cameras=pipeline.cameras[:1], self_filter=None).fused_cloud({"overhead": frame})
    assert np.isclose(near[:, 2], HEIGHT_M - 0.01, atol=1e-4).sum() == (frame == 10).sum()
