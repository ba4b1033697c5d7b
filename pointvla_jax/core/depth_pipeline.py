"""From depth frames to the policy's point cloud: the one function data, training, simulation and serving call.

    pipeline = DepthPipeline(cameras=tuple(load_calibration("calibration.json").values()),
                             crop_low=(-0.4, -0.3, 0.0), crop_high=(0.4, 0.3, 0.5), num_points=1024,
                             self_filter=SelfFilterSpec.from_json(...))
    points, mask = pipeline({"top": raw_uint16_depth}, joint_state=state, seed=(episode, step))

Steps, in this order, per call:

1. each camera's frame (uint16 raw units or float metres, `core.cameras`) is deprojected with its lens
   distortion and moved into the robot base frame; pixels without a measurement (0, NaN, outside the
   camera's [min_depth, max_depth]) give no point;
2. the cameras' points are fused (concatenated in the pipeline's camera order) and cropped to the workspace
   box [crop_low, crop_high] (steps 1-2 are one compiled pass over the pixels, `_deproject_and_crop`);
3. the robot's own points are dropped: those within the self-filter's margin of its links, posed by forward
   kinematics from the measured joint state (`core.self_filter`);
4. optionally, a voxel grid of `voxel_size` metres keeps one point per occupied voxel (their centroid,
   colours averaged, as Open3D's `voxel_down_sample`);
5. `core.points.sample_points` picks `num_points` (farthest-point or uniform, the training config's
   method; the mask marks the repeats that pad a smaller cloud), so the result is exactly what
   `preprocess_point_cloud` gives for the same fused cloud and seed.

A frame that leaves no point (an all-invalid frame, or nothing but the robot in the box) follows
`empty_point_cloud`: "error" raises `EmptyPointCloudError`, "no_points" returns the 2D-only cloud
(`core.points.no_points`). The description is JSON (`to_json` / `from_json`): an export's `policy.json`
carries it, so a deployed policy builds its cloud exactly as its training data did.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Mapping

import numba
import numpy as np

from pointvla_jax.core.cameras import (
    CalibrationError,
    DepthCamera,
    DepthFrameError,
    base_rays,
    check_registered_rgb,
    depth_scale_error,
    frame_as_float32,
    frame_scale,
)
from pointvla_jax.core.points import (
    POINT_DIMS,
    SAMPLING_METHODS,
    EmptyPointCloudError,
    check_empty_point_cloud_mode,
    format_corner,
    no_points,
    sample_points,
)
from pointvla_jax.core.self_filter import SelfFilterSpec, robot_self_filter

PIPELINE_FIELDS = ("cameras", "crop_low", "crop_high", "num_points", "point_dim", "sampling", "voxel_size",
                   "self_filter", "empty_point_cloud")


@dataclasses.dataclass(frozen=True)
class DepthPipeline:
    """Depth cameras, workspace box, self-filter and sampling of one policy (module docstring).

    Attributes:
      cameras: the depth cameras, in fusion order.
      crop_low, crop_high: (3,) workspace box corners, robot base frame, metres.
      num_points: P, the points the policy sees.
      point_dim: 3 (xyz) or 6 (xyz + the registered RGB in [0, 1]).
      sampling: "farthest" or "uniform".
      voxel_size: metres; 0 keeps every point before sampling.
      self_filter: the robot's model and joint map, or None (no self-filter: the crop must exclude the robot).
      empty_point_cloud: "error" or "no_points", what a frame that leaves no point gives.
    """

    cameras: tuple[DepthCamera, ...]
    crop_low: tuple[float, float, float]
    crop_high: tuple[float, float, float]
    num_points: int
    point_dim: int = 3
    sampling: str = "farthest"
    voxel_size: float = 0.0
    self_filter: SelfFilterSpec | None = None
    empty_point_cloud: str = "error"

    def __post_init__(self):
        cameras = tuple(self.cameras)
        if not cameras or not all(isinstance(c, DepthCamera) for c in cameras):
            raise CalibrationError("depth pipeline: expected at least one DepthCamera")
        names = [c.name for c in cameras]
        if len(set(names)) != len(names):
            raise CalibrationError(f"depth pipeline: camera names repeat in {names}")
        object.__setattr__(self, "cameras", cameras)
        for field in ("crop_low", "crop_high"):
            corner = np.asarray(getattr(self, field), np.float64)
            if corner.shape != (3,) or not np.all(np.isfinite(corner)):
                raise CalibrationError(f"depth pipeline: {field} must be 3 finite numbers (metres), got "
                                       f"{getattr(self, field)!r}")
            object.__setattr__(self, field, tuple(float(v) for v in corner))
        if any(lo >= hi for lo, hi in zip(self.crop_low, self.crop_high)):
            raise CalibrationError(f"depth pipeline: crop box needs low < high, got {list(self.crop_low)} and "
                                   f"{list(self.crop_high)}")
        if isinstance(self.num_points, bool) or not isinstance(self.num_points, (int, np.integer)) \
                or self.num_points < 1:
            raise CalibrationError(f"depth pipeline: num_points must be a positive int, got {self.num_points!r}")
        object.__setattr__(self, "num_points", int(self.num_points))
        if self.point_dim not in POINT_DIMS:
            raise CalibrationError(f"depth pipeline: point_dim must be 3 or 6, got {self.point_dim!r}")
        if self.sampling not in SAMPLING_METHODS:
            raise CalibrationError(f"depth pipeline: sampling must be one of {SAMPLING_METHODS}, got "
                                   f"{self.sampling!r}")
        if not (isinstance(self.voxel_size, (int, float)) and math.isfinite(self.voxel_size)
                and self.voxel_size >= 0):
            raise CalibrationError(f"depth pipeline: voxel_size must be >= 0 metres, got {self.voxel_size!r}")
        object.__setattr__(self, "voxel_size", float(self.voxel_size))
        if self.self_filter is not None and not isinstance(self.self_filter, SelfFilterSpec):
            raise CalibrationError("depth pipeline: self_filter must be a SelfFilterSpec or None")
        check_empty_point_cloud_mode(self.empty_point_cloud, "depth pipeline: empty_point_cloud")

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.cameras)

    def replace(self, **changes) -> DepthPipeline:
        """This pipeline with some fields changed (checked again)."""
        return dataclasses.replace(self, **changes)

    def check_frames(self, depth, rgb=None, where: str = "depth") -> None:
        """A DepthFrameError unless `depth` maps exactly this pipeline's cameras to frames (rgb: the same
        cameras' registered images when point_dim is 6)."""
        if not isinstance(depth, Mapping):
            raise DepthFrameError(f"{where}: expected {{camera: (H, W) frame}} for cameras "
                                  f"{list(self.camera_names)}, got {type(depth).__name__}")
        missing = [c for c in self.camera_names if c not in depth]
        unknown = sorted(str(c) for c in depth if c not in self.camera_names)
        if missing or unknown:
            raise DepthFrameError(f"{where}: the policy's depth cameras are {list(self.camera_names)}; missing "
                                  f"{missing}, unknown {unknown}")
        if self.point_dim == 6:
            if not isinstance(rgb, Mapping) or any(c not in rgb for c in self.camera_names):
                raise DepthFrameError(f"{where}: point_dim 6 needs the registered RGB of cameras "
                                      f"{list(self.camera_names)}")

    def fused_cloud(self, depth: Mapping, joint_state=None, rgb: Mapping | None = None,
                    where: str = "depth") -> np.ndarray:
        """Steps 1-4 (module docstring): the cropped, self-filtered (and voxelised) cloud before sampling.

        Args:
          depth: {camera: (H, W) uint16 raw units or float metres} for exactly this pipeline's cameras.
          joint_state: (state_dim,) the measured joint state; needed when there is a self-filter.
          rgb: {camera: (H, W, 3) uint8} registered to the depth, when point_dim is 6.
          where: names the frames in error messages (an episode and step, a request).
        Returns:
          (M, point_dim) float32, base frame; M may be 0.
        """
        self.check_frames(depth, rgb, where)
        if self.self_filter is not None:
            if joint_state is None:
                raise DepthFrameError(f"{where}: the policy's self-filter needs the robot's joint state "
                                      f"({self.self_filter.state_dim} values)")
            # Checked before the frames: a wrong state is an error even when a frame leaves no point.
            robot = robot_self_filter(self.self_filter)
            state = robot.check_joint_state(joint_state, f"{where}: joint state")
        low = np.asarray(self.crop_low, np.float32)
        high = np.asarray(self.crop_high, np.float32)
        # Every camera writes its points into one buffer after the previous camera's: fused without a copy.
        xyz = np.empty((sum(camera.width * camera.height for camera in self.cameras), 3), np.float32)
        pixels = np.empty(len(xyz) if self.point_dim == 6 else 0, np.int64)
        clouds, total = [], 0
        for camera in self.cameras:
            name = f"{where}[{camera.name!r}]"
            frame = frame_as_float32(camera, depth[camera.name], name, keep_uint16=True)
            scale = frame_scale(camera, depth[camera.name])
            origin, rays = base_rays(camera)
            count, measured, nearest = _deproject_and_crop(
                frame.ravel(), np.float32(scale), np.float32(camera.min_depth),
                np.float32(camera.max_depth), origin, rays, low, high, xyz, pixels, total)
            if count == 0 and measured and nearest > camera.max_depth:
                raise depth_scale_error(camera, name, nearest, scale)
            if self.point_dim == 6:
                colours = check_registered_rgb(camera, rgb[camera.name], name).reshape(-1, 3)[
                    pixels[total:total + count]]
                clouds.append(np.concatenate([xyz[total:total + count],
                                              colours.astype(np.float32) / np.float32(255.0)], -1))
            total += count
        if self.point_dim == 6:
            cloud = np.concatenate(clouds) if len(clouds) > 1 else clouds[0]
        else:
            cloud = xyz[:total]
        if self.self_filter is not None and len(cloud):
            # In place: the cloud is this call's own buffer (numpy's boolean row index of (M, 3) costs 5-10x this).
            cloud = cloud[:_drop_rows(cloud, robot.near_robot(cloud, state))]
        if self.voxel_size > 0 and len(cloud):
            cloud = voxel_downsample(cloud, self.voxel_size, low)
        return cloud

    def __call__(self, depth: Mapping, joint_state=None, rgb: Mapping | None = None, seed=0,
                 where: str = "depth") -> tuple[np.ndarray, np.ndarray]:
        """The policy's cloud of one set of frames (module docstring; arguments as `fused_cloud`).

        Args:
          seed: the sampling seed (an int, a sequence of ints or a np.random.Generator).
        Returns:
          points (num_points, point_dim) float32 and mask (num_points,) bool (False on padding repeats).
        Raises:
          DepthFrameError on frames that do not fit their cameras; EmptyPointCloudError when nothing is
          left and empty_point_cloud is "error".
        """
        cloud = self.fused_cloud(depth, joint_state, rgb, where)
        if len(cloud) == 0:
            if self.empty_point_cloud == "no_points":
                return no_points(self.num_points, self.point_dim)
            raise EmptyPointCloudError(
                f"{where}: empty after the crop to the workspace box low={format_corner(self.crop_low)} "
                f"high={format_corner(self.crop_high)}" + (" and the robot's self-filter" if self.self_filter else "")
                + f" (cameras {list(self.camera_names)}; empty_point_cloud='no_points' reads such a frame as "
                "2D-only)")
        points = sample_points(cloud, self.num_points, self.sampling, np.random.default_rng(seed))
        return points, np.arange(self.num_points) < len(cloud)

    def to_json(self) -> dict:
        """The JSON description (`from_json` reads it back equal): cameras in the calibration file's format."""
        return {"cameras": {c.name: c.to_json() for c in self.cameras}, "crop_low": list(self.crop_low),
                "crop_high": list(self.crop_high), "num_points": self.num_points, "point_dim": self.point_dim,
                "sampling": self.sampling, "voxel_size": self.voxel_size,
                "self_filter": None if self.self_filter is None else self.self_filter.to_json(),
                "empty_point_cloud": self.empty_point_cloud}

    @classmethod
    def from_json(cls, values, where: str = "depth pipeline") -> DepthPipeline:
        """A pipeline from `to_json`'s description; a CalibrationError names a missing or unknown key."""
        from pointvla_jax.core.cameras import parse_calibration

        if not isinstance(values, Mapping):
            raise CalibrationError(f"{where}: expected a map of {list(PIPELINE_FIELDS)}, got {type(values).__name__}")
        required = ("cameras", "crop_low", "crop_high", "num_points")
        missing = [k for k in required if k not in values]
        unknown = sorted(set(values) - set(PIPELINE_FIELDS))
        if missing or unknown:
            raise CalibrationError(f"{where}: missing key(s) {missing}, unknown key(s) {unknown}; expected "
                                   f"{list(required)} and optionally {list(PIPELINE_FIELDS[4:])}")
        cameras = parse_calibration({"cameras": values["cameras"]}, where)
        self_filter = values.get("self_filter")
        try:
            return cls(cameras=tuple(cameras.values()), crop_low=values["crop_low"], crop_high=values["crop_high"],
                       num_points=values["num_points"], point_dim=values.get("point_dim", 3),
                       sampling=values.get("sampling", "farthest"), voxel_size=values.get("voxel_size", 0.0),
                       self_filter=None if self_filter is None else SelfFilterSpec.from_json(
                           self_filter, f"{where}: self_filter"),
                       empty_point_cloud=values.get("empty_point_cloud", "error"))
        except ValueError as error:
            raise CalibrationError(f"{where}: {str(error).removeprefix('depth pipeline: ')}") from None


def pipeline_from_calibration(path: str, crop_low, crop_high, num_points: int, *, cameras=(), point_dim: int = 3,
                              sampling: str = "farthest", voxel_size: float = 0.0,
                              empty_point_cloud: str = "error") -> DepthPipeline:
    """The pipeline of a calibration file (docs/data.md#depth-cameras): its cameras (`cameras`: the names to
    fuse, in that order; empty: all, in file order) and its optional "self_filter" section.

    Raises CalibrationError naming the file and what is wrong (a missing key, a non-rigid extrinsic, a camera
    the file does not hold)."""
    from pointvla_jax.core.cameras import parse_calibration, read_calibration_file

    where = f"calibration file {path}"
    values = read_calibration_file(path)
    described = parse_calibration(values, where)
    names = tuple(cameras) or tuple(described)
    unknown = [c for c in names if c not in described]
    if unknown:
        raise CalibrationError(f"{where}: no camera(s) {unknown}; it holds {list(described)}")
    self_filter = values.get("self_filter")
    if isinstance(self_filter, Mapping) and isinstance(self_filter.get("model"), str):
        model = self_filter["model"]  # a relative model path is the calibration file's neighbour
        if model and not model.startswith("package://") and not os.path.isabs(model):
            self_filter = {**self_filter, "model": os.path.join(os.path.dirname(os.path.abspath(path)), model)}
    try:
        return DepthPipeline(
            cameras=tuple(described[c] for c in names), crop_low=crop_low, crop_high=crop_high,
            num_points=num_points, point_dim=point_dim, sampling=sampling, voxel_size=voxel_size,
            self_filter=None if self_filter is None else SelfFilterSpec.from_json(self_filter, f"{where}: self_filter"),
            empty_point_cloud=empty_point_cloud)
    except ValueError as error:
        raise CalibrationError(f"{where}: {error}") from None


def voxel_downsample(points: np.ndarray, voxel_size: float, origin) -> np.ndarray:
    """One point per occupied voxel of a grid of `voxel_size` metres anchored at `origin`: the centroid of
    its points (all channels averaged), voxels in order of their first point.

    Args:
      points: (M, C) float32, M >= 1; origin: (3,) a corner of the grid (the crop box's low corner).
    Returns:
      (V, C) float32, V <= M.
    """
    origin = np.asarray(origin, np.float32)
    if points.dtype == np.float32 and points.ndim == 2 and origin.shape == (3,):
        # The same keys, voxels and float64 sums, compiled: voxels numbered in the order of their first point
        # through a table of the occupied voxels, each voxel's sums in its points' order (as np.bincount adds).
        centroids, done = _voxel_centroids(np.ascontiguousarray(points), origin, np.float32(voxel_size))
        if done:
            return centroids
    keys = np.floor((points[:, :3] - origin) / np.float32(voxel_size)).astype(np.int64)
    keys -= keys.min(0)
    dims = keys.max(0) + 1
    if float(dims[0]) * float(dims[1]) * float(dims[2]) < 2.0**62:
        # One int64 per voxel, sorted once (np.unique with its index and inverse costs 7x more, by rows 30x).
        codes = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
        order = np.argsort(codes)
        ordered = codes[order]
        starts = np.flatnonzero(np.r_[True, ordered[1:] != ordered[:-1]])
        first = np.minimum.reduceat(order, starts)
        counts = np.diff(np.r_[starts, len(codes)])
        inverse = np.empty(len(codes), np.int64)
        inverse[order] = np.repeat(np.arange(len(starts)), counts)
    else:
        _, first, inverse, counts = np.unique(keys, axis=0, return_index=True, return_inverse=True,
                                              return_counts=True)
        inverse = inverse.ravel()
    # bincount adds each voxel's points in their order, as np.add.at did: the same float64 sums, far faster
    sums = np.stack([np.bincount(inverse, points[:, c].astype(np.float64), len(first))
                     for c in range(points.shape[1])], -1)
    centroids = (sums / counts[:, None]).astype(np.float32)
    return centroids[np.argsort(first)]  # first indices are distinct: any sort is stable


DENSE_VOXEL_CELLS = 1 << 21  # `_voxel_centroids` numbers voxels through a dense grid up to this size, else a hash


@numba.njit(nogil=True, cache=True)
def _voxel_centroids(points, origin, size):
    """`voxel_downsample` of float32 points (M >= 1, C): (centroids (V, C) float32, True), or (empty, False) when
    the voxel codes would not fit an int64. Keys floor((xyz - origin) / size) in float32 as numpy computes them;
    voxels numbered by their first point (a dense grid over the keys' extent, or an open-addressing table of
    the codes); float64 sums in point order divided by the counts, as float32."""
    m, channels = points.shape
    # np.floor is one instruction, math.floor a call of libm's floorf: the same integers.
    low = np.full(3, np.iinfo(np.int64).max, np.int64)
    high = np.full(3, np.iinfo(np.int64).min, np.int64)
    for p in range(m):
        for a in range(3):
            key = int(np.floor((points[p, a] - origin[a]) / size))
            low[a], high[a] = min(low[a], key), max(high[a], key)
    dims = high - low + 1
    cells = np.float64(dims[0]) * np.float64(dims[1]) * np.float64(dims[2])
    if not cells < 2.0**62:
        return np.empty((0, channels), np.float32), False
    voxel = np.empty(m, np.int64)
    count = 0
    if cells <= max(DENSE_VOXEL_CELLS, 4 * m):
        number = np.full(dims[0] * dims[1] * dims[2], -1, np.int64)
        for p in range(m):
            k0 = int(np.floor((points[p, 0] - origin[0]) / size)) - low[0]
            k1 = int(np.floor((points[p, 1] - origin[1]) / size)) - low[1]
            k2 = int(np.floor((points[p, 2] - origin[2]) / size)) - low[2]
            code = (k0 * dims[1] + k1) * dims[2] + k2
            if number[code] < 0:
                number[code] = count
                count += 1
            voxel[p] = number[code]
    else:
        bits = 1
        while (1 << bits) < 2 * m:
            bits += 1
        slots = (1 << bits) - 1
        table_code = np.full(1 << bits, -1, np.int64)
        table_voxel = np.empty(1 << bits, np.int64)
        shift = np.uint64(64 - bits)
        for p in range(m):
            k0 = int(np.floor((points[p, 0] - origin[0]) / size)) - low[0]
            k1 = int(np.floor((points[p, 1] - origin[1]) / size)) - low[1]
            k2 = int(np.floor((points[p, 2] - origin[2]) / size)) - low[2]
            code = (k0 * dims[1] + k1) * dims[2] + k2
            slot = np.int64((np.uint64(code) * np.uint64(0x9E3779B97F4A7C15)) >> shift)
            while table_code[slot] != code and table_code[slot] != -1:
                slot = (slot + 1) & slots
            if table_code[slot] == -1:
                table_code[slot] = code
                table_voxel[slot] = count
                count += 1
            voxel[p] = table_voxel[slot]
    sums = np.zeros((count, channels), np.float64)
    counts = np.zeros(count, np.int64)
    for p in range(m):
        v = voxel[p]
        counts[v] += 1
        for c in range(channels):
            sums[v, c] += np.float64(points[p, c])
    centroids = np.empty((count, channels), np.float32)
    for v in range(count):
        for c in range(channels):
            centroids[v, c] = np.float32(sums[v, c] / np.float64(counts[v]))
    return centroids, True


_FLOAT32_MAX = np.float32(np.finfo(np.float32).max)


@numba.njit(nogil=True, cache=True)
def _drop_rows(points, drop):
    """Moves the rows of points (M, C) where drop (M,) bool is False to its front, in order; returns their count."""
    kept = 0
    for p in range(points.shape[0]):
        if not drop[p]:
            for c in range(points.shape[1]):
                points[kept, c] = points[p, c]
            kept += 1
    return kept


@numba.njit(nogil=True, cache=True)
def _deproject_and_crop(frame, scale, min_depth, max_depth, origin, rays, low, high, xyz, pixels, start):
    """Steps 1-2 for one camera in one pass: returns (points written, any pixel measured, nearest measured
    depth in metres). Writes base-frame xyz (origin + z * ray, float32, the same operations as
    `cameras.deproject`) and, where `pixels` is not empty, pixel indices of the points inside [low, high], in
    row-major pixel order, from row `start` of both. frame: uint16 or float32 (each value as float32 times
    scale: uint16 converts exactly)."""
    count = start
    measured = False
    nearest = np.float32(np.inf)
    keep_pixels = pixels.shape[0] > 0
    for i in range(frame.shape[0]):
        z = np.float32(frame[i]) * scale
        if not z > 0:  # 0 is no measurement; NaN fails the comparison too
            continue
        if z > _FLOAT32_MAX:  # inf (this loop with z == inf instead took twice as long)
            continue
        measured = True
        nearest = min(nearest, z)
        if z < min_depth or z > max_depth:
            continue
        x = origin[0] + z * rays[i, 0]
        if x < low[0] or x > high[0]:
            continue
        y = origin[1] + z * rays[i, 1]
        if y < low[1] or y > high[1]:
            continue
        w = origin[2] + z * rays[i, 2]
        if w < low[2] or w > high[2]:
            continue
        xyz[count, 0], xyz[count, 1], xyz[count, 2] = x, y, w
        if keep_pixels:
            pixels[count] = i
        count += 1
    return count - start, measured, nearest

