"""pointvla_jax.core.cameras against oracles no one here wrote: OpenCV's undistortion and projection (RealSense's
Brown-Conrady is OpenCV's k1 k2 p1 p2 k3 model), librealsense's rsutil.h transcribed in float64 numpy (its
inverse Brown-Conrady), a numpy pinhole reference (what Open3D's `create_from_depth_image` computes; Open3D itself
is in the bench extra only, bench/depth_pipeline.py checks it), and the calibration file's bad inputs."""

import json

import cv2
import numpy as np
import pytest

from pointvla_jax.core.cameras import (
    CalibrationError,
    DepthCamera,
    DepthFrameError,
    base_rays,
    deproject,
    load_calibration,
    metric_depth,
    parse_calibration,
    project,
    undistorted_coordinates,
)

# A D435's 640x480 colour stream as rs.intrinsics reports it (fx, fy, ppx, ppy and its five coefficients), and a
# stronger lens, so that the iteration's convergence is tested where it is slowest (the image corners).
WIDTH, HEIGHT = 640, 480
FX, FY, CX, CY = 615.3, 615.6, 320.9, 241.8
D435_COEFFS = (-0.0555, 0.0654, -0.00077, 0.00063, -0.0209)
STRONG_COEFFS = (0.12, -0.25, 0.0015, -0.002, 0.09)
IDENTITY = np.eye(4).tolist()


def camera(model="brown_conrady", coeffs=D435_COEFFS, **fields) -> DepthCamera:
    values = dict(name="cam", width=WIDTH, height=HEIGHT, fx=FX, fy=FY, cx=CX, cy=CY, extrinsics=IDENTITY,
                  distortion=model, coeffs=coeffs)
    return DepthCamera(**{**values, **fields})


def pixel_grid(step: int = 7) -> tuple[np.ndarray, np.ndarray]:
    """(u, v) float32 of every `step`-th pixel, the last row and column (the corners) included."""
    cols = np.unique(np.r_[np.arange(0, WIDTH, step), WIDTH - 1]).astype(np.float32)
    rows = np.unique(np.r_[np.arange(0, HEIGHT, step), HEIGHT - 1]).astype(np.float32)
    v, u = np.meshgrid(rows, cols, indexing="ij")
    return u.ravel(), v.ravel()


def rsutil_project(coeffs, model, x, y):
    """rsutil.h `rs2_project_point_to_pixel`'s distortion of normalised (x, y), float64: the vendor's forward map."""
    k1, k2, p1, p2, k3 = coeffs
    r2 = x * x + y * y
    f = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
    if model == "inverse_brown_conrady":  # RS2_DISTORTION_INVERSE_BROWN_CONRADY: tangential of the scaled point
        x, y = x * f, y * f
        return x + 2 * p1 * x * y + p2 * (r2 + 2 * x * x), y + 2 * p2 * x * y + p1 * (r2 + 2 * y * y)
    # RS2_DISTORTION_BROWN_CONRADY: x f + the tangential term of the unscaled point (OpenCV's)
    return x * f + 2 * p1 * x * y + p2 * (r2 + 2 * x * x), y * f + 2 * p2 * x * y + p1 * (r2 + 2 * y * y)


def rsutil_deproject_inverse(coeffs, x, y, iterations=10):
    """rsutil.h `rs2_deproject_pixel_to_point`'s RS2_DISTORTION_INVERSE_BROWN_CONRADY loop, float64."""
    k1, k2, p1, p2, k3 = coeffs
    x0, y0 = x, y
    for _ in range(iterations):
        r2 = x * x + y * y
        icdist = 1 / (1 + ((k3 * r2 + k2) * r2 + k1) * r2)
        xq, yq = x / icdist, y / icdist
        delta_x = 2 * p1 * xq * yq + p2 * (r2 + 2 * xq * xq)
        delta_y = 2 * p2 * xq * yq + p1 * (r2 + 2 * yq * yq)
        x, y = (x0 - delta_x) * icdist, (y0 - delta_y) * icdist
    return x, y


# ---------------------------------------------------------------------------------------------------- (a) OpenCV


@pytest.mark.parametrize("coeffs", [D435_COEFFS, STRONG_COEFFS], ids=["d435", "strong"])
def test_brown_conrady_deprojection_matches_opencv_undistort_points(coeffs):
    """librealsense iterates 10 times, OpenCV's undistortPoints loop with COUNT 10: the same normalised
    coordinates, to float32 rounding (< 3e-7, i.e. 2e-4 px at f = 615), over the whole 640x480 image."""
    cam = camera("brown_conrady", coeffs)
    u, v = pixel_grid()
    x, y = undistorted_coordinates(cam, u, v)
    assert x.dtype == np.float32 and y.dtype == np.float32
    pixels = np.stack([u, v], -1).astype(np.float64)[:, None]
    reference = cv2.undistortPoints(pixels, cam.intrinsic_matrix, np.array(coeffs),
                                    criteria=(cv2.TERM_CRITERIA_COUNT, 10, 0))[:, 0]
    np.testing.assert_allclose(x, reference[:, 0], rtol=0, atol=3e-7)
    np.testing.assert_allclose(y, reference[:, 1], rtol=0, atol=3e-7)
    # and the 10 iterations have converged: OpenCV run to its fixed point differs no more (D435) or by < 1e-5
    converged = cv2.undistortPoints(pixels, cam.intrinsic_matrix, np.array(coeffs),
                                    criteria=(cv2.TERM_CRITERIA_COUNT, 200, 0))[:, 0]
    np.testing.assert_allclose(x, converged[:, 0], rtol=0, atol=1e-5)


@pytest.mark.parametrize("coeffs", [D435_COEFFS, STRONG_COEFFS], ids=["d435", "strong"])
def test_brown_conrady_projection_matches_opencv_project_points(coeffs):
    """`project` of a brown_conrady camera is OpenCV's projectPoints (and rsutil.h's), to 2e-4 px (float32)."""
    cam = camera("brown_conrady", coeffs)
    rng = np.random.default_rng(0)
    points = np.stack([rng.uniform(-0.55, 0.55, 500), rng.uniform(-0.4, 0.4, 500), np.ones(500)], -1)
    points *= rng.uniform(0.3, 3.0, (500, 1))
    reference, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), cam.intrinsic_matrix, np.array(coeffs))
    np.testing.assert_allclose(project(cam, points), reference[:, 0], rtol=0, atol=2e-4)


# ---------------------------------------------------------------------------------- (b) inverse Brown-Conrady


@pytest.mark.parametrize("coeffs", [D435_COEFFS, STRONG_COEFFS], ids=["d435", "strong"])
def test_inverse_brown_conrady_matches_rsutil(coeffs):
    """inverse_brown_conrady means rsutil.h's model: projection x_d = f x + t(f x) (tangential of the radially
    scaled point), deprojection its ten fixed-point iterations. Ours (float32) equals the float64 transcription
    of the vendor's loop to float32 rounding, and it inverts the vendor's forward map to < 1e-3 px.

    (Older rsutil.h, before the loop, deprojected with the forward polynomial once; the current header and
    src/rs.cpp iterate, and that is what a live camera's SDK does today.)"""
    cam = camera("inverse_brown_conrady", coeffs)
    u, v = pixel_grid()
    x, y = undistorted_coordinates(cam, u, v)
    x0, y0 = (u.astype(np.float64) - CX) / FX, (v.astype(np.float64) - CY) / FY
    rx, ry = rsutil_deproject_inverse(coeffs, x0, y0)
    np.testing.assert_allclose(x, rx, rtol=0, atol=3e-7)
    np.testing.assert_allclose(y, ry, rtol=0, atol=3e-7)
    dx, dy = rsutil_project(coeffs, "inverse_brown_conrady", x.astype(np.float64), y.astype(np.float64))
    np.testing.assert_allclose(dx * FX + CX, u, rtol=0, atol=1e-3)
    np.testing.assert_allclose(dy * FY + CY, v, rtol=0, atol=1e-3)
    # the two models really differ (the tangential term's argument): a mix-up would not pass the checks above
    bx, _ = undistorted_coordinates(camera("brown_conrady", coeffs), u, v)
    assert np.abs(bx - x).max() > 1e-6


def test_inverse_brown_conrady_projection_matches_rsutil():
    cam = camera("inverse_brown_conrady", STRONG_COEFFS)
    rng = np.random.default_rng(1)
    points = np.stack([rng.uniform(-0.5, 0.5, 300), rng.uniform(-0.4, 0.4, 300), np.ones(300)], -1)
    points *= rng.uniform(0.2, 4, (300, 1))  # inside the image
    x, y = points[:, 0] / points[:, 2], points[:, 1] / points[:, 2]
    dx, dy = rsutil_project(STRONG_COEFFS, "inverse_brown_conrady", x, y)
    np.testing.assert_allclose(project(cam, points), np.stack([dx * FX + CX, dy * FY + CY], -1), rtol=0, atol=2e-4)


# ----------------------------------------------------------------------------------------------- (c) round trip


@pytest.mark.parametrize("model,coeffs", [("none", (0.0,) * 5), ("brown_conrady", D435_COEFFS),
                                          ("brown_conrady", STRONG_COEFFS), ("inverse_brown_conrady", D435_COEFFS),
                                          ("inverse_brown_conrady", STRONG_COEFFS)])
def test_project_of_deproject_is_the_pixel(model, coeffs):
    """Every pixel of a frame → its point → `project` → the same pixel (< 1e-3 px), and the point lies on the
    pixel's ray at its depth (z exactly the metric depth)."""
    cam = camera(model, coeffs, depth_scale=0.001)
    rng = np.random.default_rng(2)
    depth = rng.integers(200, 4000, cam.shape).astype(np.uint16)
    points = deproject(cam, depth)  # identity extrinsics: camera frame = base frame
    assert points.shape == (WIDTH * HEIGHT, 3) and points.dtype == np.float32
    np.testing.assert_allclose(points[:, 2], depth.ravel().astype(np.float32) * np.float32(0.001), rtol=1e-7)
    rows, cols = np.indices(cam.shape)
    pixels = project(cam, points)
    np.testing.assert_allclose(pixels[:, 0], cols.ravel(), rtol=0, atol=1e-3)
    np.testing.assert_allclose(pixels[:, 1], rows.ravel(), rtol=0, atol=1e-3)


@pytest.mark.parametrize("model", ["brown_conrady", "inverse_brown_conrady"])
def test_deproject_of_project_is_the_point(model):
    cam = camera(model, STRONG_COEFFS)
    rng = np.random.default_rng(3)
    points = np.stack([rng.uniform(-0.5, 0.5, 400), rng.uniform(-0.38, 0.38, 400), np.ones(400)], -1)
    points *= rng.uniform(0.3, 3, (400, 1))
    u, v = project(cam, points).T
    x, y = undistorted_coordinates(cam, u, v)
    np.testing.assert_allclose(np.stack([x, y], -1) * points[:, 2:], points[:, :2], rtol=0, atol=2e-6 * 3)


def test_negligible_coefficients_are_the_pinhole():
    u, v = pixel_grid(31)
    tiny = camera("brown_conrady", (1e-9, 0.0, 0.0, 0.0, 0.0))
    np.testing.assert_array_equal(np.stack(undistorted_coordinates(tiny, u, v)),
                                  np.stack(undistorted_coordinates(camera("none", (0.0,) * 5), u, v)))


# ------------------------------------------------------------------------------------------------ (d) pinhole


def pinhole_reference(depth_units: np.ndarray, fx, fy, cx, cy, depth_scale, max_depth):
    """What Open3D's create_from_depth_image(depth, intrinsic, depth_scale=1/depth_scale, depth_trunc=max_depth,
    project_valid_depth_only=True) computes, in float64: (u - cx) z / fx, (v - cy) z / fy, z, row-major, dropping
    z = 0 and z > depth_trunc."""
    z = depth_units.astype(np.float64) * depth_scale
    rows, cols = np.indices(z.shape)
    keep = (z > 0) & (z <= max_depth)
    z, rows, cols = z[keep], rows[keep], cols[keep]
    return np.stack([(cols - cx) * z / fx, (rows - cy) * z / fy, z], -1)


@pytest.mark.parametrize("depth_scale", [0.001, 0.00025], ids=["d435", "l515"])
def test_pinhole_uint16_matches_the_reference(depth_scale):
    # max_depth no raw unit reaches exactly (the range test is float32, the vendor's arithmetic)
    cam = camera("none", (0.0,) * 5, depth_scale=depth_scale, max_depth=2.99987)
    rng = np.random.default_rng(4)
    depth = rng.integers(0, int(4.0 / depth_scale), cam.shape).astype(np.uint16)
    depth[rng.random(cam.shape) < 0.1] = 0
    reference = pinhole_reference(depth, FX, FY, CX, CY, depth_scale, 2.99987)
    points = deproject(cam, depth)
    assert len(points) == len(reference) < depth.size
    np.testing.assert_allclose(points, reference, rtol=2e-6, atol=1e-6)


def test_float_metric_depth_and_invalid_pixels():
    """Float frames are metres, whatever the camera's depth_scale (it scales raw uint16 units); 0, NaN, inf,
    negative and out-of-range pixels give no point; `metric_depth` marks them NaN."""
    cam = camera("none", (0.0,) * 5, min_depth=0.2, max_depth=2.0, width=4, height=2, cx=1.5, cy=0.5, fx=2.0,
                 fy=2.0)
    frame = np.array([[0.0, np.nan, np.inf, -1.0], [0.1, 0.2, 2.0, 2.5]], np.float32)
    metres = metric_depth(cam, frame)
    np.testing.assert_array_equal(np.isfinite(metres), [[0, 0, 0, 0], [0, 1, 1, 0]])
    np.testing.assert_allclose(deproject(cam, frame), [[-0.05, 0.05, 0.2], [0.5, 0.5, 2.0]], atol=1e-7)
    halved = camera("none", (0.0,) * 5, min_depth=0.2, max_depth=2.0, width=4, height=2, cx=1.5, cy=0.5, fx=2.0,
                    fy=2.0, depth_scale=0.5)
    np.testing.assert_array_equal(metric_depth(halved, frame), metres)
    raw = np.array([[0, 0, 0, 0], [0, 1, 4, 5]], np.uint16)  # 0.5, 2 and 2.5 m
    np.testing.assert_array_equal(np.isfinite(metric_depth(halved, raw)), [[0, 0, 0, 0], [0, 1, 1, 0]])


# ----------------------------------------------------------------------------- (e) conventions and extrinsics


def random_pose(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    rotation = q * np.sign(np.diag(r))
    if np.linalg.det(rotation) < 0:
        rotation[:, 0] *= -1
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rotation, rng.uniform(-1, 1, 3)
    return pose


def test_extrinsics_move_camera_points_to_the_base_frame():
    pose = random_pose(5)
    local = camera("brown_conrady", STRONG_COEFFS, depth_scale=0.001)
    moved = camera("brown_conrady", STRONG_COEFFS, depth_scale=0.001, extrinsics=pose.tolist())
    depth = np.random.default_rng(6).integers(300, 3000, local.shape).astype(np.uint16)
    camera_frame = deproject(local, depth).astype(np.float64)
    np.testing.assert_allclose(deproject(moved, depth), camera_frame @ pose[:3, :3].T + pose[:3, 3], atol=2e-6)


def test_opengl_convention_is_opencv_with_y_and_z_flipped():
    """An OpenGL camera (x right, y up, looking along -z: MuJoCo's) at pose P sees what an OpenCV camera at
    P diag(1, -1, -1) sees; hand-checked: the principal point's pixel at depth 2 lies 2 m along the pose's -z."""
    pose = random_pose(7)
    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    gl = camera("brown_conrady", D435_COEFFS, extrinsics=pose.tolist(), convention="opengl")
    cv = camera("brown_conrady", D435_COEFFS, extrinsics=(pose @ flip).tolist(), convention="opencv")
    depth = np.random.default_rng(8).uniform(0.3, 3.0, gl.shape).astype(np.float32)
    np.testing.assert_allclose(deproject(gl, depth), deproject(cv, depth), atol=1e-6)
    centre = camera("none", (0.0,) * 5, cx=320.0, cy=240.0, extrinsics=pose.tolist(), convention="opengl")
    frame = np.zeros(centre.shape, np.float32)
    frame[240, 320], frame[240, 320 + 100] = 2.0, 2.0
    points = deproject(centre, frame)
    np.testing.assert_allclose(points[0], pose[:3, 3] - 2.0 * pose[:3, 2], atol=1e-6)
    # 100 px right of the principal point: +x of the camera (the same in both conventions)
    np.testing.assert_allclose(points[1] - points[0], 2.0 * 100 / FX * pose[:3, 0], atol=1e-6)


def test_base_rays_are_cached_and_read_only():
    cam = camera()
    origin, rays = base_rays(cam)
    assert base_rays(camera())[1] is rays and rays.shape == (WIDTH * HEIGHT, 3) and not rays.flags.writeable


# ------------------------------------------------------------------------------------------- (f) bad input


def entry(**changes) -> dict:
    values = {"width": WIDTH, "height": HEIGHT, "fx": FX, "fy": FY, "cx": CX, "cy": CY,
              "distortion": {"model": "brown_conrady", "coeffs": list(D435_COEFFS)}, "depth_scale": 0.001,
              "min_depth": 0.1, "max_depth": 4.0, "extrinsics": random_pose(9).tolist(), "convention": "opencv"}
    values.update(changes)
    return {key: value for key, value in values.items() if value is not None}


def test_calibration_json_and_yaml_files_parse_the_same(tmp_path):
    yaml = pytest.importorskip("yaml")
    contents = {"cameras": {"top": entry(), "wrist": entry(distortion={"model": "inverse_brown_conrady",
                                                                         "coeffs": list(STRONG_COEFFS)},
                                                            convention="opengl")}}
    (tmp_path / "c.json").write_text(json.dumps(contents))
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(contents))
    (tmp_path / "c.yml").write_text(yaml.safe_dump(contents))
    cameras = load_calibration(str(tmp_path / "c.json"))
    assert list(cameras) == ["top", "wrist"]
    assert load_calibration(str(tmp_path / "c.yaml")) == cameras == load_calibration(str(tmp_path / "c.yml"))
    top = cameras["top"]
    assert (top.distortion, top.coeffs, top.depth_scale, top.convention) == ("brown_conrady", D435_COEFFS, 0.001,
                                                                            "opencv")
    assert cameras["wrist"].distortion == "inverse_brown_conrady" and cameras["wrist"].convention == "opengl"
    # to_json is the file's entry: it reads back equal
    assert parse_calibration({"cameras": {n: c.to_json() for n, c in cameras.items()}}) == cameras
    # the optional fields' defaults
    minimal = parse_calibration({"cameras": {"a": entry(distortion=None, depth_scale=None, min_depth=None,
                                                        max_depth=None, convention=None)}})["a"]
    assert (minimal.distortion, minimal.coeffs, minimal.depth_scale, minimal.min_depth, minimal.max_depth,
            minimal.convention) == ("none", (0.0,) * 5, 1.0, 0.0, 10.0, "opencv")


def calibration_error(values) -> str:
    with pytest.raises(CalibrationError) as error:
        parse_calibration(values, "calibration file c.json")
    message = str(error.value)
    assert "\n" not in message
    return message


def test_missing_and_unknown_keys_are_named():
    missing = entry(fx=None)
    message = calibration_error({"cameras": {"top": missing}})
    assert "camera 'top'" in message and "missing key(s) ['fx']" in message and "c.json" in message
    message = calibration_error({"cameras": {"top": entry(fov=60)}})
    assert "unknown key(s) ['fov']" in message
    message = calibration_error({"cameras": {"top": entry(extrinsics=None, ppx=CX)}})
    assert "missing key(s) ['extrinsics']" in message and "unknown key(s) ['ppx']" in message
    assert "expected {\"cameras\"" in calibration_error({"top": entry()})
    assert "at least one camera" in calibration_error({"cameras": {}})
    message = calibration_error({"cameras": {"top": entry(distortion={"model": "brown_conrady", "k1": 0.1})}})
    assert "distortion must be" in message
    message = calibration_error({"cameras": {"top": entry(distortion={"model": "kannala_brandt4"})}})
    assert "'kannala_brandt4' is not one of" in message
    message = calibration_error({"cameras": {"top": entry(distortion={"model": "brown_conrady",
                                                                        "coeffs": [0.1, 0.2, 0.0, 0.0]})}})
    assert "5 finite numbers (k1, k2, p1, p2, k3)" in message
    message = calibration_error({"cameras": {"top": entry(distortion={"model": "brown_conrady", "coeffs": 0.1})}})
    assert "coeffs must be a list of 5 numbers" in message
    assert "convention 'ros' is not one of" in calibration_error({"cameras": {"top": entry(convention="ros")}})
    assert "width must be a positive int" in calibration_error({"cameras": {"top": entry(width=640.5)}})
    assert "fx must be a finite number" in calibration_error({"cameras": {"top": entry(fx="615")}})


def test_non_rigid_extrinsics_are_refused():
    pose = random_pose(10)
    scaled = pose.copy()
    scaled[:3, :3] *= 1.01
    message = calibration_error({"cameras": {"top": entry(extrinsics=scaled.tolist())}})
    assert "camera 'top'" in message and "rotation is not orthonormal" in message
    sheared = pose.copy()
    sheared[0, 1] += 0.05
    assert "not orthonormal" in calibration_error({"cameras": {"top": entry(extrinsics=sheared.tolist())}})
    mirrored = pose @ np.diag([1.0, 1.0, -1.0, 1.0])
    assert "not a rigid transform" in calibration_error({"cameras": {"top": entry(extrinsics=mirrored.tolist())}})
    transposed = pose.T  # column-major printing: the translation lands in the last row
    assert "last row must be [0, 0, 0, 1]" in calibration_error(
        {"cameras": {"top": entry(extrinsics=transposed.tolist())}})
    assert "4x4" in calibration_error({"cameras": {"top": entry(extrinsics=pose[:3].tolist())}})
    # a rotation printed to 6 decimals is still rigid
    rounded = np.round(pose, 6)
    assert parse_calibration({"cameras": {"top": entry(extrinsics=rounded.tolist())}})["top"].pose[3, 3] == 1


def test_intrinsics_of_another_image_size_are_refused():
    # a 1280x720 stream's intrinsics (principal point near (640, 360)) given with a 640x480 image
    message = calibration_error({"cameras": {"top": entry(fx=920.0, fy=920.0, cx=641.2, cy=362.5)}})
    assert "principal point (641.2, 362.5) is 50% of the image's size from the centre of the 640x480" in message
    assert "do not match the image size" in message
    # an 848x480 stream's (a D435's ppx ~424): inside the 640-wide image, but 16% of its width off centre
    assert "is 16% of the image's size" in calibration_error({"cameras": {"top": entry(cx=423.6, cy=240.8)}})
    # a D435's own, 1.5% off centre, is fine
    assert parse_calibration({"cameras": {"top": entry(cx=329.4, cy=243.9)}})["top"].cx == 329.4
    assert "focal lengths must be positive" in calibration_error({"cameras": {"top": entry(fx=-615.0)}})
    assert "min_depth < max_depth" in calibration_error({"cameras": {"top": entry(min_depth=5.0)}})
    assert "depth_scale must be positive" in calibration_error({"cameras": {"top": entry(depth_scale=0.0)}})


def test_unreadable_calibration_files(tmp_path):
    with pytest.raises(CalibrationError, match="does not exist"):
        load_calibration(str(tmp_path / "missing.json"))
    (tmp_path / "bad.json").write_text("{\"cameras\": ")
    with pytest.raises(CalibrationError, match="bad.json: cannot be parsed"):
        load_calibration(str(tmp_path / "bad.json"))
    (tmp_path / "bad.yaml").write_text("cameras: [unclosed")
    with pytest.raises(CalibrationError, match="bad.yaml: cannot be parsed"):
        load_calibration(str(tmp_path / "bad.yaml"))


def test_frames_of_the_wrong_shape_or_dtype_are_named():
    cam = camera(depth_scale=0.001)
    with pytest.raises(DepthFrameError, match=r"depth\['cam'\]: expected shape \(480, 640\) \(H, W\) for camera "
                                              r"'cam', got \(640, 480\)"):
        deproject(cam, np.zeros((WIDTH, HEIGHT), np.uint16))
    with pytest.raises(DepthFrameError, match="expected shape"):
        deproject(cam, np.zeros((HEIGHT, WIDTH, 1), np.uint16))
    for dtype in (np.int32, np.uint8, np.int16, bool):
        with pytest.raises(DepthFrameError, match=f"expected uint16 raw units or float metres, got dtype "
                                                  f"{np.dtype(dtype)}"):
            deproject(cam, np.zeros(cam.shape, dtype))


def test_a_frame_beyond_max_range_asks_about_millimetres():
    """A uint16 frame in millimetres read with depth_scale 1 (or a float frame in millimetres) puts every pixel
    hundreds of metres away: one line that asks "is the depth in millimetres?"."""
    rng = np.random.default_rng(11)
    millimetres = rng.integers(400, 1500, (HEIGHT, WIDTH)).astype(np.uint16)
    millimetres[:10] = 0
    unscaled = camera(max_depth=4.0)  # depth_scale 1.0
    with pytest.raises(DepthFrameError) as error:
        deproject(unscaled, millimetres)
    message = str(error.value)
    assert "is the depth in millimetres?" in message and "max_depth 4 m" in message and "400 m" in message
    assert "\n" not in message
    with pytest.raises(DepthFrameError, match="is the depth in millimetres"):
        deproject(unscaled, millimetres.astype(np.float32))
    # the right scale is fine, and so is a frame with nothing measured or with some pixels in range
    assert len(deproject(camera(max_depth=4.0, depth_scale=0.001), millimetres)) == millimetres.size - 10 * WIDTH
    assert len(deproject(unscaled, np.zeros((HEIGHT, WIDTH), np.uint16))) == 0
    some = np.where(rng.random((HEIGHT, WIDTH)) < 0.01, 3, millimetres).astype(np.uint16)
    assert len(deproject(unscaled, some)) == np.count_nonzero(some == 3)
