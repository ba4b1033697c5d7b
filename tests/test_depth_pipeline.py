"""pointvla_jax.core.depth_pipeline: the compiled deproject+crop kernel against `cameras.deproject` +
`points.crop_to_box` (exactly), the sampled cloud against `points.preprocess_point_cloud`, FPS against `fpsample`,
voxels against a numpy reference, the self-filter step, empty clouds, bad frames and the JSON description."""

import json

import numpy as np
import pytest
from test_self_filter import ARM_MJCF, JOINTS, STATE

from pointvla_jax.core.cameras import CalibrationError, DepthCamera, DepthFrameError, deproject
from pointvla_jax.core.depth_pipeline import DepthPipeline, voxel_downsample
from pointvla_jax.core.points import EmptyPointCloudError, crop_to_box, preprocess_point_cloud
from pointvla_jax.core.self_filter import SelfFilterError, SelfFilterSpec, robot_self_filter

LOW, HIGH = (-0.35, -0.3, -0.02), (0.4, 0.3, 0.3)


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> list:
    """Camera-to-base pose (OpenCV axes: z forward, y down) of a camera at `eye` looking at `target`."""
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = np.stack([x, np.cross(z, x), z], -1), eye
    return pose.tolist()


def cameras(size=(120, 160)) -> tuple[DepthCamera, ...]:
    """Three cameras around a table: a Brown-Conrady D435, an inverse Brown-Conrady one, a pinhole in OpenGL axes."""
    h, w = size
    f = 0.96 * w
    top = DepthCamera("top", w, h, f, f, w / 2 - 0.3, h / 2 + 0.4, look_at((0.0, -0.3, 0.9), (0.05, 0.0, 0.0)),
                      "brown_conrady", (-0.0555, 0.0654, -0.00077, 0.00063, -0.0209), depth_scale=0.001,
                      min_depth=0.1, max_depth=3.0)
    left = DepthCamera("left", w, h, f, f, w / 2, h / 2, look_at((-0.6, 0.4, 0.5), (0.0, 0.0, 0.0)),
                       "inverse_brown_conrady", (0.12, -0.25, 0.0015, -0.002, 0.09), depth_scale=0.00025,
                       max_depth=4.0)
    gl = (np.array(look_at((0.6, 0.4, 0.5), (0.0, 0.0, 0.05))) @ np.diag([1.0, -1.0, -1.0, 1.0])).tolist()
    right = DepthCamera("right", w, h, f, f, w / 2, h / 2, gl, convention="opengl")
    return top, left, right


def frames(cams, seed=0, zeros=0.1) -> dict:
    """Random frames in each camera's units (uint16 raw or float metres) with missing pixels."""
    rng = np.random.default_rng(seed)
    out = {}
    for cam in cams:
        metres = rng.uniform(0.3, 1.4, cam.shape)
        metres[rng.random(cam.shape) < zeros] = 0
        if cam.depth_scale == 1.0:
            frame = metres.astype(np.float32)
            frame[rng.random(cam.shape) < 0.02] = np.nan
            frame[rng.random(cam.shape) < 0.01] = np.inf
            out[cam.name] = frame
        else:
            out[cam.name] = np.round(metres / cam.depth_scale).astype(np.uint16)
    return out


def reference_cloud(cams, depth, rgb=None) -> np.ndarray:
    return crop_to_box(np.concatenate([deproject(c, depth[c.name], None if rgb is None else rgb[c.name])
                                       for c in cams]), LOW, HIGH)


@pytest.fixture(scope="module")
def arm_spec(tmp_path_factory) -> SelfFilterSpec:
    path = tmp_path_factory.mktemp("arm") / "arm.xml"
    path.write_text(ARM_MJCF)
    return SelfFilterSpec(model=str(path), bodies=("arm",), joints=JOINTS, state_dim=4, margin=0.01)


def test_kernel_equals_deproject_and_crop_exactly():
    """Each camera alone and the three fused (in the pipeline's order), a full 640x480 frame included."""
    cams = cameras()
    depth = frames(cams)
    for cam in cams:
        cloud = DepthPipeline((cam,), LOW, HIGH, 64).fused_cloud({cam.name: depth[cam.name]})
        assert 0 < len(cloud) < cam.width * cam.height
        np.testing.assert_array_equal(cloud, reference_cloud((cam,), depth))
    pipeline = DepthPipeline(cams, LOW, HIGH, 64)
    np.testing.assert_array_equal(pipeline.fused_cloud(depth), reference_cloud(cams, depth))
    big = cameras((480, 640))[:1]
    big_depth = frames(big, seed=1)
    np.testing.assert_array_equal(DepthPipeline(big, LOW, HIGH, 64).fused_cloud(big_depth),
                                  reference_cloud(big, big_depth))


@pytest.mark.parametrize("sampling", ["farthest", "uniform"])
@pytest.mark.parametrize("num_points", [256, 50_000])  # fewer and more than the fused cloud holds
def test_the_sampled_cloud_is_preprocess_point_cloud_of_the_fused_one(sampling, num_points):
    cams = cameras()
    depth = frames(cams, seed=2)
    pipeline = DepthPipeline(cams, LOW, HIGH, num_points, sampling=sampling)
    points, mask = pipeline(depth, seed=(7, 3))
    expected_points, expected_mask = preprocess_point_cloud(reference_cloud(cams, depth), LOW, HIGH, num_points, 3,
                                                            sampling, (7, 3))
    np.testing.assert_array_equal(points, expected_points)
    np.testing.assert_array_equal(mask, expected_mask)
    assert points.shape == (num_points, 3) and points.dtype == np.float32 and mask.dtype == bool


def test_farthest_point_sampling_matches_fpsample():
    """Our FPS (`sample_points`'s kernel) from fpsample's start index picks fpsample's exact-FPS indices, and its
    coverage (the largest distance from a cloud point to its nearest sample) equals QuickFPS's to 2%."""
    fpsample = pytest.importorskip("fpsample")
    from scipy.spatial import cKDTree

    from pointvla_jax.core.points import farthest_point_indices_from

    cams = cameras((240, 320))
    cloud = DepthPipeline(cams, LOW, HIGH, 1024).fused_cloud(frames(cams, seed=3))
    assert len(cloud) > 20_000
    ours = farthest_point_indices_from(cloud, 1024, 11)
    np.testing.assert_array_equal(ours, fpsample.fps_sampling(cloud, 1024, start_idx=11))
    quick = fpsample.bucket_fps_kdline_sampling(cloud, 1024, h=7, start_idx=11)

    def coverage(indices):
        return cKDTree(cloud[indices]).query(cloud)[0].max()

    assert coverage(ours) <= 1.02 * coverage(quick)
    # and the pipeline's FPS is that kernel: its points cover the cloud as well
    points, _ = DepthPipeline(cams, LOW, HIGH, 1024).__call__(frames(cams, seed=3), seed=0)
    assert cKDTree(points).query(cloud)[0].max() <= 1.05 * coverage(quick)


@pytest.mark.parametrize("fill", ["zeros", "nan", "outside_the_box"])
def test_a_frame_without_points_follows_empty_point_cloud(fill):
    cam = cameras()[0]
    if fill == "zeros":
        frame = np.zeros(cam.shape, np.uint16)
    elif fill == "nan":
        cam = cameras()[2]  # float metres
        frame = np.full(cam.shape, np.nan, np.float32)
    else:
        frame = np.full(cam.shape, 2000, np.uint16)  # 2 m from a camera 0.9 m above the table: below the box
    with pytest.raises(EmptyPointCloudError) as error:
        DepthPipeline((cam,), LOW, HIGH, 32)({cam.name: frame}, where="episode 3 step 9")
    message = str(error.value)
    assert message.startswith("episode 3 step 9: empty after the crop") and "no_points" in message
    points, mask = DepthPipeline((cam,), LOW, HIGH, 32, point_dim=6,
                                 empty_point_cloud="no_points")({cam.name: frame}, rgb={cam.name: np.zeros(
                                     (*cam.shape, 3), np.uint8)})
    np.testing.assert_array_equal(points, np.zeros((32, 6), np.float32))
    np.testing.assert_array_equal(mask, np.zeros(32, bool))


def test_missing_and_unknown_cameras_are_named():
    cams = cameras()
    depth = frames(cams)
    pipeline = DepthPipeline(cams, LOW, HIGH, 32)
    with pytest.raises(DepthFrameError, match=r"request 4: the policy's depth cameras are \['top', 'left', "
                                              r"'right'\]; missing \['left'\], unknown \['wrist'\]"):
        pipeline({"top": depth["top"], "right": depth["right"], "wrist": depth["left"]}, where="request 4")
    with pytest.raises(DepthFrameError, match=r"expected \{camera: \(H, W\) frame\}"):
        pipeline(depth["top"])
    with pytest.raises(DepthFrameError, match=r"depth\['left'\]: expected shape \(120, 160\)"):
        pipeline({**depth, "left": depth["left"].T})
    with pytest.raises(DepthFrameError, match="got dtype int32"):
        pipeline({**depth, "top": depth["top"].astype(np.int32)})
    with pytest.raises(CalibrationError, match="camera names repeat"):
        DepthPipeline((cams[0], cams[0]), LOW, HIGH, 32)


def test_a_frame_in_millimetres_asks_about_millimetres():
    top = cameras()[0]
    unscaled = DepthCamera(**{**top.__dict__, "depth_scale": 1.0})
    frame = frames((top,))["top"]  # raw millimetres
    with pytest.raises(DepthFrameError, match=r"depth\['top'\]: every measured pixel lies beyond max_depth 3 m .*"
                                              r"is the depth in millimetres\?"):
        DepthPipeline((unscaled,), LOW, HIGH, 32)({"top": frame})


def test_point_dim_6_carries_the_registered_colours():
    cams = cameras()
    depth = frames(cams, seed=4)
    rng = np.random.default_rng(5)
    rgb = {c.name: rng.integers(0, 256, (*c.shape, 3)).astype(np.uint8) for c in cams}
    pipeline = DepthPipeline(cams, LOW, HIGH, 512, point_dim=6)
    cloud = pipeline.fused_cloud(depth, rgb=rgb)
    np.testing.assert_array_equal(cloud, reference_cloud(cams, depth, rgb))
    assert cloud.shape[1] == 6 and 0 <= cloud[:, 3:].min() and cloud[:, 3:].max() <= 1
    points, mask = pipeline(depth, rgb=rgb, seed=1)
    np.testing.assert_array_equal(points, preprocess_point_cloud(cloud, LOW, HIGH, 512, 6, "farthest", 1)[0])
    with pytest.raises(DepthFrameError, match="point_dim 6 needs the registered RGB"):
        pipeline(depth)
    with pytest.raises(DepthFrameError, match=r"uint8 \(120, 160, 3\) registered to its depth, got uint8 "
                                              r"\(60, 80, 3\)"):
        pipeline(depth, rgb={**rgb, "top": rgb["top"][::2, ::2]})


def voxel_reference(points: np.ndarray, size: float, origin) -> np.ndarray:
    """Per voxel (floor((p - origin) / size), float32 as the pipeline), the mean of its points, voxels in the order
    of their first point: Open3D's voxel_down_sample averaging, the loop written out."""
    keys = np.floor((points[:, :3] - np.float32(origin)) / np.float32(size)).astype(np.int64)
    voxels: dict = {}
    for key, point in zip(map(tuple, keys), points.astype(np.float64)):
        voxels.setdefault(key, []).append(point)
    return np.array([np.mean(v, 0) for v in voxels.values()], np.float32)


@pytest.mark.parametrize("point_dim", [3, 6])
def test_voxel_downsample_matches_the_reference(point_dim):
    rng = np.random.default_rng(6)
    points = rng.uniform(-0.3, 0.3, (5000, point_dim)).astype(np.float32)
    points[:, 3:] = rng.random((5000, point_dim - 3))
    down = voxel_downsample(points, 0.05, LOW)
    np.testing.assert_allclose(down, voxel_reference(points, 0.05, LOW), rtol=0, atol=1e-6)
    assert len(down) < len(points)
    cams = cameras()
    depth = frames(cams, seed=7)
    rgb = {c.name: rng.integers(0, 256, (*c.shape, 3)).astype(np.uint8) for c in cams}
    pipeline = DepthPipeline(cams, LOW, HIGH, 128, point_dim=point_dim, voxel_size=0.01)
    raw = reference_cloud(cams, depth, rgb if point_dim == 6 else None)
    np.testing.assert_allclose(pipeline.fused_cloud(depth, rgb=rgb), voxel_reference(raw, 0.01, LOW), atol=1e-6)


@pytest.mark.parametrize("point_dim", [3, 6])
def test_the_self_filter_step(arm_spec, point_dim):
    """fused_cloud with a self-filter = the cropped cloud without the points `near_robot` marks at the state (the
    pipeline drops them in place, colours with their points)."""
    cams = cameras()
    depth = frames(cams, seed=8)
    rgb = {c.name: np.random.default_rng(9).integers(0, 256, (*c.shape, 3)).astype(np.uint8) for c in cams}
    pipeline = DepthPipeline(cams, LOW, HIGH, 256, point_dim=point_dim, self_filter=arm_spec)
    cloud = reference_cloud(cams, depth, rgb if point_dim == 6 else None)
    near = robot_self_filter(arm_spec).near_robot(cloud, STATE)
    assert 0 < near.sum() < len(cloud)
    np.testing.assert_array_equal(pipeline.fused_cloud(depth, STATE, rgb), cloud[~near])
    points, mask = pipeline(depth, STATE, rgb, seed=2)
    np.testing.assert_array_equal(points, preprocess_point_cloud(cloud[~near], LOW, HIGH, 256, point_dim, "farthest",
                                                                 2)[0])
    with pytest.raises(DepthFrameError, match=r"needs the robot's joint state \(4 values\)"):
        pipeline(depth, rgb=rgb)
    for state in (STATE[:3], np.r_[STATE, 0.0]):
        with pytest.raises(SelfFilterError, match=r"depth: joint state: the self-filter reads a joint state of shape "
                                                  r"\(4,\)"):
            pipeline(depth, state, rgb)


def test_a_wrong_joint_state_is_an_error_even_when_the_frame_is_empty(arm_spec):
    cam = cameras()[0]
    pipeline = DepthPipeline((cam,), LOW, HIGH, 16, self_filter=arm_spec, empty_point_cloud="no_points")
    empty = {"top": np.zeros(cam.shape, np.uint16)}
    assert not pipeline(empty, STATE)[1].any()
    with pytest.raises(SelfFilterError, match=r"reads a joint state of shape \(4,\)"):
        pipeline(empty, STATE[:2])


def test_json_round_trip_and_unknown_keys(arm_spec):
    for self_filter, point_dim in ((None, 3), (arm_spec, 6)):
        pipeline = DepthPipeline(cameras(), LOW, HIGH, 512, point_dim=point_dim, sampling="uniform",
                                 voxel_size=0.005, self_filter=self_filter, empty_point_cloud="no_points")
        description = json.loads(json.dumps(pipeline.to_json()))
        assert DepthPipeline.from_json(description) == pipeline
        assert DepthPipeline.from_json(description).camera_names == ("top", "left", "right")
    description = DepthPipeline(cameras(), LOW, HIGH, 512, self_filter=arm_spec).to_json()
    with pytest.raises(CalibrationError, match=r"policy.json: missing key\(s\) \[\], unknown key\(s\) \['points'\]"):
        DepthPipeline.from_json({**description, "points": 1024}, "policy.json")
    with pytest.raises(CalibrationError, match=r"missing key\(s\) \['num_points'\]"):
        DepthPipeline.from_json({k: v for k, v in description.items() if k != "num_points"})
    broken_camera = {**description["cameras"]["left"], "skew": 0.0}
    with pytest.raises(CalibrationError, match=r"camera 'left': missing key\(s\) \[\], unknown key\(s\) \['skew'\]"):
        DepthPipeline.from_json({**description, "cameras": {**description["cameras"], "left": broken_camera}})
    with pytest.raises(CalibrationError, match=r"self_filter: missing key\(s\) \[\], unknown key\(s\) \['radius'\]"):
        DepthPipeline.from_json({**description, "self_filter": {**description["self_filter"], "radius": 0.1}})
    with pytest.raises(CalibrationError, match="crop box needs low < high"):
        DepthPipeline.from_json({**description, "crop_low": list(HIGH)})
    with pytest.raises(CalibrationError, match="point_dim must be 3 or 6"):
        DepthPipeline.from_json({**description, "point_dim": 4})
    with pytest.raises(CalibrationError, match="empty_point_cloud"):
        DepthPipeline.from_json({**description, "empty_point_cloud": "skip"})
