"""Depth cameras as a robot describes them: intrinsics, lens distortion, depth units, range, pose.

    cameras = load_calibration("calibration.json")          # {name: DepthCamera}
    xyz = deproject(cameras["top"], raw_uint16_depth)        # (M, 3) float32, robot base frame

A `DepthCamera` holds what a RealSense SDK reports for a stream (`rs.intrinsics`: width, height,
ppx/ppy, fx/fy, the distortion model and its five coefficients in OpenCV's k1 k2 p1 p2 k3 order), the
stream's depth scale (metres per raw unit: 0.001 on a D435, 0.00025 on an L515; 1.0 for metric float
depth), the valid depth range, and a hand-eye calibration: the 4x4 camera-to-base transform, whose
camera axes follow `convention` ("opencv": x right, y down, looking along +z, RealSense's; "opengl":
x right, y up, looking along -z, MuJoCo's).

Deprojection follows librealsense's `rs2_deproject_pixel_to_point` (src/rs.cpp, declared in
include/librealsense2/rsutil.h) exactly, in float32: pixel (column u, row v), no half-pixel shift,
goes to x = (u - ppx) / fx, y = (v - ppy) / fy, then

* "none" (or all five coefficients below float32's epsilon): as it is;
* "brown_conrady": the coefficients distort (they map an undistorted point to the pixel, OpenCV's
  model); ten fixed-point iterations x <- (x0 - dx(x)) / f(r2), OpenCV's `undistortPoints` loop;
* "inverse_brown_conrady": the coefficients describe librealsense's forward projection
  x_d = f(r2) x + t(f(r2) x) (the tangential term t of the radially scaled point); deprojection inverts it
  with the vendor's ten iterations;

then the camera-frame point is depth * (x, y, 1). Each pixel's ray depends on the intrinsics alone, so a
camera computes its (H*W, 3) table of rays in the base frame once (`base_rays`): a frame's points are
`origin + depth * ray`, the deprojection, the axis convention and the extrinsic transform in one product.

Depth frames: uint16 raw units (times the camera's `depth_scale`: what a RealSense streams) or float
metres (what the SDK's, a simulator's or LeRobot's metric frames hold; `depth_scale` does not apply). A
pixel carries no measurement when it is 0, not finite, or outside [min_depth, max_depth] metres.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
from collections.abc import Mapping

import numpy as np

DISTORTION_MODELS = ("none", "brown_conrady", "inverse_brown_conrady")
CONVENTIONS = ("opencv", "opengl")
# The vendor's iteration count ("10 iterations determined empirically", src/rs.cpp).
UNDISTORT_ITERATIONS = 10
# The principal point's largest distance from the image centre, as a fraction of the image's width / height.
MAX_PRINCIPAL_POINT_OFFSET = 0.12
REQUIRED_FIELDS = ("width", "height", "fx", "fy", "cx", "cy", "extrinsics")
OPTIONAL_FIELDS = {"distortion": {"model": "none", "coeffs": [0.0] * 5}, "depth_scale": 1.0, "min_depth": 0.0,
                   "max_depth": 10.0, "convention": "opencv"}
# A rotation whose R Rᵀ differs from the identity by more than this is not a rotation (a scale, a shear or
# a transposed matrix): hand-eye calibrations are printed to 6 decimals or more.
RIGID_TOLERANCE = 1e-4
# A calibration file's sections: the cameras, and optionally the robot's self-filter (core.self_filter).
CALIBRATION_SECTIONS = ("cameras", "self_filter")
# uint16 frames scaled to metres: the dtypes a depth stream sends.
DEPTH_DTYPES = ("uint16", "float16", "float32", "float64")


class CalibrationError(ValueError):
    """A camera description that cannot be right: a missing or unknown key, a non-rigid pose, bad sizes."""


class DepthFrameError(ValueError):
    """A depth frame that does not fit its camera: shape, dtype, or a depth scale that puts it out of range."""


@dataclasses.dataclass(frozen=True)
class DepthCamera:
    """One depth camera (module docstring); lengths in metres, intrinsics in pixels.

    Attributes:
      name: the camera's name (the key of its depth frames).
      width, height: the depth image's size W, H.
      fx, fy, cx, cy: focal lengths and principal point (RealSense's fx, fy, ppx, ppy).
      distortion: one of DISTORTION_MODELS; coeffs: (k1, k2, p1, p2, k3).
      depth_scale: metres per raw unit (1.0: the frames are metric already).
      min_depth, max_depth: the valid range, metres, 0 <= min < max.
      extrinsics: the (4, 4) camera-to-base transform, row-major, as nested tuples.
      convention: "opencv" or "opengl", the camera axes `extrinsics` maps from.
    """

    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    extrinsics: tuple[tuple[float, ...], ...]
    distortion: str = "none"
    coeffs: tuple[float, ...] = (0.0,) * 5
    depth_scale: float = 1.0
    min_depth: float = 0.0
    max_depth: float = 10.0
    convention: str = "opencv"

    def __post_init__(self):
        where = f"camera {self.name!r}"
        for field in ("width", "height"):
            value = getattr(self, field)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise CalibrationError(f"{where}: {field} must be a positive int (pixels), got {value!r}")
            object.__setattr__(self, field, int(value))
        for field in ("fx", "fy", "cx", "cy", "depth_scale", "min_depth", "max_depth"):
            value = getattr(self, field)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.number)) or not math.isfinite(value):
                raise CalibrationError(f"{where}: {field} must be a finite number, got {value!r}")
            object.__setattr__(self, field, float(value))
        if self.fx <= 0 or self.fy <= 0:
            raise CalibrationError(f"{where}: focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        # A depth camera's principal point lies within a few percent of the image's centre (a D435's within 2%);
        # one far from it belongs to a calibration of another size, e.g. 848x480 intrinsics (ppx ~424) given
        # with a 640x480 frame.
        off = max(abs(self.cx - (self.width - 1) / 2) / self.width, abs(self.cy - (self.height - 1) / 2) / self.height)
        if off > MAX_PRINCIPAL_POINT_OFFSET:
            raise CalibrationError(
                f"{where}: principal point ({self.cx:g}, {self.cy:g}) is {off:.0%} of the image's size from the "
                f"centre of the {self.width}x{self.height} image (at most {MAX_PRINCIPAL_POINT_OFFSET:.0%}): the "
                f"intrinsics do not match the image size (intrinsics of another resolution?)")
        if self.depth_scale <= 0:
            raise CalibrationError(f"{where}: depth_scale must be positive (metres per raw unit), got "
                                   f"{self.depth_scale}")
        if not 0 <= self.min_depth < self.max_depth:
            raise CalibrationError(f"{where}: expected 0 <= min_depth < max_depth (metres), got "
                                   f"{self.min_depth} and {self.max_depth}")
        if self.distortion not in DISTORTION_MODELS:
            raise CalibrationError(f"{where}: distortion model {self.distortion!r} is not one of {DISTORTION_MODELS}")
        try:
            coeffs = tuple(float(c) for c in self.coeffs)
        except (TypeError, ValueError):
            raise CalibrationError(f"{where}: distortion coeffs must be a list of 5 numbers (k1, k2, p1, p2, k3), "
                                   f"got {self.coeffs!r}") from None
        if len(coeffs) != 5 or not all(math.isfinite(c) for c in coeffs):
            raise CalibrationError(f"{where}: distortion coeffs must be 5 finite numbers (k1, k2, p1, p2, k3), "
                                   f"got {list(self.coeffs)}")
        object.__setattr__(self, "coeffs", coeffs)
        if self.convention not in CONVENTIONS:
            raise CalibrationError(f"{where}: convention {self.convention!r} is not one of {CONVENTIONS}")
        object.__setattr__(self, "extrinsics", check_rigid(self.extrinsics, f"{where}: extrinsics"))

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of this camera's depth frames."""
        return self.height, self.width

    @property
    def pose(self) -> np.ndarray:
        """(4, 4) float64 camera-to-base transform."""
        return np.array(self.extrinsics, np.float64)

    @property
    def intrinsic_matrix(self) -> np.ndarray:
        """(3, 3) float64 [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def to_json(self) -> dict:
        """The calibration file's entry of this camera (`from_json` reads it back equal)."""
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy, "cx": self.cx,
                "cy": self.cy, "distortion": {"model": self.distortion, "coeffs": list(self.coeffs)},
                "depth_scale": self.depth_scale, "min_depth": self.min_depth, "max_depth": self.max_depth,
                "extrinsics": [list(row) for row in self.extrinsics], "convention": self.convention}

    @classmethod
    def from_json(cls, name: str, values, where: str = "calibration") -> DepthCamera:
        """A camera from its calibration entry; a CalibrationError names a missing or unknown key."""
        where = f"{where}: camera {name!r}"
        if not isinstance(values, Mapping):
            raise CalibrationError(f"{where}: expected a map of the camera's fields, got {type(values).__name__}")
        missing = [key for key in REQUIRED_FIELDS if key not in values]
        unknown = sorted(set(values) - set(REQUIRED_FIELDS) - set(OPTIONAL_FIELDS))
        if missing or unknown:
            raise CalibrationError(f"{where}: missing key(s) {missing}, unknown key(s) {unknown}; a camera has "
                                   f"{list(REQUIRED_FIELDS)} and optionally {list(OPTIONAL_FIELDS)}")
        distortion = values.get("distortion", OPTIONAL_FIELDS["distortion"])
        if not isinstance(distortion, Mapping) or set(distortion) - {"model", "coeffs"} or "model" not in distortion:
            raise CalibrationError(f"{where}: distortion must be {{\"model\": one of {list(DISTORTION_MODELS)}, "
                                   f"\"coeffs\": [k1, k2, p1, p2, k3]}}, got {distortion!r}")
        coeffs = distortion.get("coeffs", [0.0] * 5)
        try:
            return cls(name=name, width=values["width"], height=values["height"], fx=values["fx"], fy=values["fy"],
                       cx=values["cx"], cy=values["cy"], extrinsics=values["extrinsics"],
                       distortion=distortion["model"], coeffs=tuple(coeffs) if _is_sequence(coeffs) else coeffs,
                       depth_scale=values.get("depth_scale", 1.0), min_depth=values.get("min_depth", 0.0),
                       max_depth=values.get("max_depth", 10.0), convention=values.get("convention", "opencv"))
        except CalibrationError as error:
            raise CalibrationError(f"{where.rsplit(': camera', 1)[0]}: {error}") from None
        except (TypeError, ValueError) as error:
            raise CalibrationError(f"{where}: {error}") from None


def _is_sequence(value) -> bool:
    return isinstance(value, (list, tuple, np.ndarray))


def check_rigid(matrix, where: str) -> tuple[tuple[float, ...], ...]:
    """A (4, 4) rigid transform [[R, t], [0, 0, 0, 1]] with R a rotation, as nested float tuples."""
    try:
        array = np.asarray(matrix, np.float64)
    except (TypeError, ValueError):
        raise CalibrationError(f"{where}: expected a 4x4 matrix of numbers, got {matrix!r}") from None
    if array.shape != (4, 4) or not np.all(np.isfinite(array)):
        raise CalibrationError(f"{where}: expected a finite 4x4 matrix (row-major), got shape {array.shape}")
    rotation = array[:3, :3]
    error = float(np.abs(rotation @ rotation.T - np.eye(3)).max())
    if error > RIGID_TOLERANCE or np.linalg.det(rotation) < 0:
        raise CalibrationError(
            f"{where}: not a rigid transform: its rotation is not orthonormal (|R Rᵀ - I| = {error:.2g}, "
            f"det {np.linalg.det(rotation):.3g}); expected [[R, t], [0, 0, 0, 1]] camera-to-base, row-major")
    if not np.allclose(array[3], [0.0, 0.0, 0.0, 1.0]):
        raise CalibrationError(f"{where}: the last row must be [0, 0, 0, 1], got {array[3].tolist()} "
                               "(row-major: the translation is the last column)")
    return tuple(tuple(float(v) for v in row) for row in array)


def parse_calibration(values, where: str = "calibration") -> dict[str, DepthCamera]:
    """{"cameras": {NAME: entry}} (the calibration file's contents) → {name: DepthCamera}, in file order."""
    if not isinstance(values, Mapping) or "cameras" not in values:
        raise CalibrationError(f"{where}: expected {{\"cameras\": {{NAME: {{...}}}}}}, got "
                               f"{sorted(values) if isinstance(values, Mapping) else type(values).__name__}")
    unknown = sorted(set(map(str, values)) - set(CALIBRATION_SECTIONS))
    if unknown:
        raise CalibrationError(f"{where}: unknown key(s) {unknown}; a calibration file holds "
                               f"{list(CALIBRATION_SECTIONS)}")
    cameras = values["cameras"]
    if not isinstance(cameras, Mapping) or not cameras:
        raise CalibrationError(f"{where}: \"cameras\" must map at least one camera name to its fields")
    return {str(name): DepthCamera.from_json(str(name), entry, where) for name, entry in cameras.items()}


def read_calibration_file(path: str) -> dict:
    """The contents of a calibration file (JSON, or YAML by its .yaml/.yml suffix)."""
    if not os.path.isfile(path):
        raise CalibrationError(f"calibration file {path!r} does not exist")
    with open(path) as handle:
        text = handle.read()
    try:
        if path.endswith((".yaml", ".yml")):
            import yaml

            return yaml.safe_load(text)
        return json.loads(text)
    except Exception as error:  # json and yaml raise their own types
        raise CalibrationError(f"calibration file {path}: cannot be parsed: {error}") from None


def load_calibration(path: str) -> dict[str, DepthCamera]:
    """{name: DepthCamera} of a calibration file (format: docs/data.md#depth-cameras)."""
    return parse_calibration(read_calibration_file(path), f"calibration file {path}")


def undistorted_coordinates(camera: DepthCamera, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The normalised image coordinates (x, y) of pixels (u, v), float32, the vendor's deprojection.

    Args:
      u, v: float arrays of one shape, pixel column and row (no half-pixel shift).
    Returns:
      x, y float32 of that shape: the camera-frame point at depth z is (x z, y z, z) (OpenCV axes).
    """
    f32 = np.float32
    x = (np.asarray(u, f32) - f32(camera.cx)) / f32(camera.fx)
    y = (np.asarray(v, f32) - f32(camera.cy)) / f32(camera.fy)
    k1, k2, p1, p2, k3 = (f32(c) for c in camera.coeffs)
    if camera.distortion == "none" or all(abs(c) < np.finfo(np.float32).eps for c in camera.coeffs):
        return x, y
    x0, y0 = x, y
    one, two = f32(1.0), f32(2.0)
    for _ in range(UNDISTORT_ITERATIONS):
        r2 = x * x + y * y
        icdist = one / (one + ((k3 * r2 + k2) * r2 + k1) * r2)
        if camera.distortion == "inverse_brown_conrady":
            xq, yq = x / icdist, y / icdist
        else:
            xq, yq = x, y
        delta_x = two * p1 * xq * yq + p2 * (r2 + two * xq * xq)
        delta_y = two * p2 * xq * yq + p1 * (r2 + two * yq * yq)
        x = (x0 - delta_x) * icdist
        y = (y0 - delta_y) * icdist
    return x, y


def project(camera: DepthCamera, points: np.ndarray) -> np.ndarray:
    """Camera-frame points (OpenCV axes) → pixels (u, v), librealsense's `rs2_project_point_to_pixel`.

    Args:
      points: (..., 3) float, z > 0.
    Returns:
      (..., 2) float32 pixel column and row.
    """
    points = np.asarray(points, np.float32)
    x, y = points[..., 0] / points[..., 2], points[..., 1] / points[..., 2]
    k1, k2, p1, p2, k3 = (np.float32(c) for c in camera.coeffs)
    if camera.distortion != "none":
        r2 = x * x + y * y
        f = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
        if camera.distortion == "inverse_brown_conrady":  # the tangential term of the scaled point
            x, y = x * f, y * f
            xs, ys = x, y
        else:
            xs, ys = x * f, y * f
        x, y = (xs + 2 * p1 * x * y + p2 * (r2 + 2 * x * x), ys + 2 * p2 * x * y + p1 * (r2 + 2 * y * y))
    return np.stack([x * np.float32(camera.fx) + np.float32(camera.cx),
                     y * np.float32(camera.fy) + np.float32(camera.cy)], -1)


@functools.lru_cache(maxsize=32)
def base_rays(camera: DepthCamera) -> tuple[np.ndarray, np.ndarray]:
    """(origin (3,) float32, rays (H*W, 3) float32): pixel i (row-major) at metric depth z is the base-frame
    point origin + z * rays[i]. Computed once per camera (kept: a camera is immutable)."""
    rows, cols = np.indices(camera.shape, dtype=np.float32)
    x, y = undistorted_coordinates(camera, cols.ravel(), rows.ravel())
    camera_rays = np.stack([x, y, np.ones_like(x)], -1).astype(np.float64)
    if camera.convention == "opengl":
        camera_rays = camera_rays * np.array([1.0, -1.0, -1.0])
    pose = camera.pose
    rays = (camera_rays @ pose[:3, :3].T).astype(np.float32)
    rays.setflags(write=False)
    return pose[:3, 3].astype(np.float32), rays


def frame_scale(camera: DepthCamera, depth) -> float:
    """Metres per unit of a frame: the camera's depth_scale for integer (raw) frames, 1 for float (metric) ones."""
    return 1.0 if np.asarray(depth).dtype.kind == "f" else camera.depth_scale


def frame_as_float32(camera: DepthCamera, depth, where: str | None = None, keep_uint16: bool = False) -> np.ndarray:
    """A frame of `camera`, checked, as (H, W) float32 in its own units (`frame_scale` turns them into metres);
    keep_uint16: a uint16 frame stays uint16 (C-contiguous), for a consumer that converts each value itself.

    Raises DepthFrameError on a frame of the wrong shape or dtype for its camera."""
    where = where or f"depth[{camera.name!r}]"
    frame = np.asarray(depth)
    if frame.dtype.name not in DEPTH_DTYPES:
        raise DepthFrameError(f"{where}: expected uint16 raw units or float metres, got dtype {frame.dtype}")
    if frame.shape != camera.shape:
        raise DepthFrameError(f"{where}: expected shape {camera.shape} (H, W) for camera {camera.name!r}, got "
                              f"{frame.shape}")
    if keep_uint16 and frame.dtype == np.uint16:
        return np.ascontiguousarray(frame)
    return np.ascontiguousarray(frame, np.float32)


def depth_scale_error(camera: DepthCamera, where: str, nearest: float, scale: float) -> DepthFrameError:
    """The error of a frame whose every measured pixel lies beyond max_depth, `nearest` metres the nearest
    at `scale` metres per unit."""
    return DepthFrameError(
        f"{where}: every measured pixel lies beyond max_depth {camera.max_depth:g} m (the nearest at {nearest:.4g} m "
        f"at {scale:g} m per unit): is the depth in millimetres? Float frames are metres; raw uint16 frames "
        f"are scaled by the camera's depth_scale (metres per unit: 0.001 for a D435, 0.00025 for an L515)")


def metric_depth(camera: DepthCamera, depth, where: str | None = None) -> np.ndarray:
    """A raw frame of `camera` as (H, W) float32 metres, NaN where there is no measurement (module docstring).

    Raises DepthFrameError on a frame of the wrong shape or dtype, or one whose every measured pixel lies
    beyond max_depth (a depth scale off by a unit: "is the depth in millimetres?")."""
    where = where or f"depth[{camera.name!r}]"
    scale = frame_scale(camera, depth)
    metres = frame_as_float32(camera, depth, where) * np.float32(scale)
    measured = np.isfinite(metres) & (metres > 0)
    valid = measured & (metres >= camera.min_depth) & (metres <= camera.max_depth)
    if measured.any() and not valid.any():
        nearest = float(metres[measured].min())
        if nearest > camera.max_depth:
            raise depth_scale_error(camera, where, nearest, scale)
    return np.where(valid, metres, np.float32(np.nan))


def deproject(camera: DepthCamera, depth, rgb=None, where: str | None = None) -> np.ndarray:
    """A raw depth frame → its measured pixels as base-frame points (the reference path; the pipeline's
    compiled kernel gives the same points, `core.depth_pipeline`).

    Args:
      depth: (H, W) uint16 raw units or float metres (module docstring).
      rgb: optional (H, W, 3) uint8 image registered to the depth frame.
    Returns:
      (M, 3) float32 xyz in the base frame, or (M, 6) with rgb in [0, 1] appended; pixels in row-major order.
    """
    metres = metric_depth(camera, depth, where).ravel()
    origin, rays = base_rays(camera)
    valid = np.flatnonzero(np.isfinite(metres))
    points = origin + metres[valid, None] * rays[valid]
    if rgb is None:
        return points.astype(np.float32)
    colours = check_registered_rgb(camera, rgb, where).reshape(-1, 3)[valid].astype(np.float32) / 255.0
    return np.concatenate([points, colours], -1).astype(np.float32)


def check_registered_rgb(camera: DepthCamera, rgb, where: str | None = None) -> np.ndarray:
    """uint8 (H, W, 3) colours registered to `camera`'s depth frames, or a DepthFrameError."""
    image = np.asarray(rgb)
    if image.dtype != np.uint8 or image.shape != (*camera.shape, 3):
        raise DepthFrameError(f"{where or camera.name}: the colours of a depth camera must be uint8 "
                              f"{(*camera.shape, 3)} registered to its depth, got {image.dtype} {image.shape}")
    return image
