"""Point clouds on the host: checks, depth back-projection, workspace crop, fixed-count sampling.

The one implementation of point-cloud preprocessing, in numpy (farthest-point
sampling in a compiled numba kernel that releases the GIL). Every consumer calls
these functions, so training, evaluation, serving and simulation see the same
crop and sampling for the same seed:

* the tf.data pipeline (`data/transforms.py`, through `tf.numpy_function`),
* the policy at inference and the simulator (`preprocess_point_cloud` on one
  live cloud),
* the conversion CLIs (`depth_to_points`, `check_point_cloud`),
* the model boundary (`check_point_cloud` on a (B, N, C) batch, also under `jit`).

Shapes: `N` points in, `M` after the crop, `P` the fixed count out; `C` is 3
(xyz) or 6 (xyz + rgb in [0, 1]).
"""

from __future__ import annotations

import numpy as np

SAMPLING_METHODS = ("uniform", "farthest")
POINT_DIMS = (3, 6)
CAMERA_CONVENTIONS = ("opencv", "opengl")
# What a policy or a simulated camera does with a cloud that holds no point inside the workspace box:
# "error" raises EmptyPointCloudError; "no_points" passes an all-False mask, the injector's 2D-only path.
EMPTY_POINT_CLOUD_MODES = ("error", "no_points")


class PointCloudError(ValueError):
    """A point cloud that cannot be used: wrong shape or dtype, non-finite values, empty."""


class EmptyPointCloudError(PointCloudError):
    """A well-formed cloud with no point in it (none captured, or none left inside the workspace box): the
    one error a live pipeline may answer by holding an earlier cloud (`SimConfig.hold_last_point_cloud`) or,
    asked to, by reading the scene as holding no points (`EMPTY_POINT_CLOUD_MODES`)."""


def check_empty_point_cloud_mode(mode: str, name: str = "empty_point_cloud") -> str:
    """`mode` if it is one of EMPTY_POINT_CLOUD_MODES, else a ValueError naming `name`."""
    if mode not in EMPTY_POINT_CLOUD_MODES:
        raise ValueError(f"{name}: expected one of {EMPTY_POINT_CLOUD_MODES}, got {mode!r}")
    return mode


def no_points(num_points: int, point_dim: int) -> tuple[np.ndarray, np.ndarray]:
    """The cloud of a scene with nothing in the workspace box: (num_points, point_dim) float32 zeros and an
    all-False (num_points,) mask, which the injector reads as a 2D-only sample (it adds nothing)."""
    return np.zeros((num_points, point_dim), np.float32), np.zeros(num_points, bool)


def check_point_cloud(points, mask=None, *, point_dim: int | None = None, name: str = "point cloud"):
    """Checks one cloud (N, C) or a batch (B, N, C) and returns it as float32.

    Shape checks always run; dtype and value checks (NaN/inf among the valid
    points, no valid point at all) run when the arrays are concrete, i.e.
    outside `jit`: call this where data enters a compiled function.

    Args:
      points: (N, C) or (B, N, C) float array, C = 3 or 6 (or `point_dim`);
        numpy, a JAX array or a tracer.
      mask: optional bool array of points.shape[:-1], True on valid points
        (padding rows may hold anything).
      point_dim: the channel count required; None accepts 3 or 6.
      name: what to call the cloud in error messages (e.g. an episode and step).
    Returns:
      points as float32 numpy when concrete; a tracer unchanged.
    Raises:
      PointCloudError (a ValueError) naming what is wrong.
    """
    if not hasattr(points, "shape"):
        points = np.asarray(points)
    shape = tuple(points.shape)
    expected = (point_dim,) if point_dim else POINT_DIMS
    if len(shape) not in (2, 3) or shape[-1] not in expected:
        channels = " or ".join(map(str, expected))
        if len(shape) in (2, 3):
            raise PointCloudError(f"{name} has {shape[-1]} channels per point, expected {channels} (xyz or xyz+rgb)")
        raise PointCloudError(f"{name}: expected shape (N, {channels}) or (batch, N, {channels}), got {shape}")
    if shape[-2] == 0:
        raise EmptyPointCloudError(f"{name} is empty: shape {shape} holds no points (an empty point cloud "
                                   "cannot be sampled or encoded)")
    if mask is not None and tuple(mask.shape) != shape[:-1]:
        raise PointCloudError(f"{name}: mask has shape {tuple(mask.shape)}, expected {shape[:-1]}")
    if _is_traced(points) or _is_traced(mask):
        return points
    values = np.asarray(points)
    if not (np.issubdtype(values.dtype, np.floating) or values.dtype.name == "bfloat16"):
        raise PointCloudError(f"{name}: expected a float array, got dtype {values.dtype}")
    values = values.astype(np.float32, copy=False)
    valid = np.ones(shape[:-1], bool) if mask is None else np.asarray(mask, bool)
    bad = ~np.isfinite(values).all(-1) & valid
    if bad.any():
        where = np.argwhere(bad)[0]
        at = f"point {where[0]}" if len(where) == 1 else f"batch {where[0]}, point {where[1]}"
        raise PointCloudError(f"{name}: contains {int(bad.sum())} non-finite (NaN or inf) valid points, first at {at}")
    if mask is not None:
        empty = ~valid.reshape(-1, shape[-2]).any(-1)
        if empty.any():
            raise PointCloudError(f"{name} has no valid points for batch element(s) {np.flatnonzero(empty).tolist()}")
    return values


def _is_traced(array) -> bool:
    if array is None or isinstance(array, np.ndarray):
        return False
    import jax  # only when handed something that is not numpy

    return isinstance(array, jax.core.Tracer)


def depth_to_points(
    depth: np.ndarray,
    intrinsics: np.ndarray,
    extrinsics: np.ndarray,
    rgb: np.ndarray | None = None,
    convention: str = "opencv",
    max_depth: float = np.inf,
) -> np.ndarray:
    """Back-projects a depth image to world-frame points.

    Pixel (row v, column u) with depth z along the camera axis goes to the camera
    frame point ((u - cx) z / fx, (v - cy) z / fy, z) (OpenCV: x right, y down,
    looking along +z). With `convention="opengl"` (MuJoCo, OpenGL: y up, looking
    along -z) the camera-frame point is (x, -y, -z) instead. Pixels with a
    non-finite depth, depth <= 0 or depth > `max_depth` carry no measurement and
    are dropped.

    Args:
      depth: (H, W) float, metric depth along the camera's viewing axis.
      intrinsics: (3, 3) float, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], pixels.
      extrinsics: (4, 4) float, camera-to-world transform [[R, t], [0, 1]].
      rgb: optional (H, W, 3) uint8 image registered with the depth image.
      convention: "opencv" or "opengl", the camera frame's axes (see above).
      max_depth: depths beyond this are dropped (e.g. the far wall).
    Returns:
      (M, 3) float32 xyz, or (M, 6) with rgb in [0, 1] appended when `rgb` is given.
    """
    depth = np.asarray(depth, dtype=np.float64)
    intrinsics = np.asarray(intrinsics, dtype=np.float64)
    extrinsics = np.asarray(extrinsics, dtype=np.float64)
    if depth.ndim != 2:
        raise PointCloudError(f"depth: expected shape (H, W), got {depth.shape}")
    if intrinsics.shape != (3, 3):
        raise PointCloudError(f"intrinsics: expected shape (3, 3), got {intrinsics.shape}")
    if extrinsics.shape != (4, 4):
        raise PointCloudError(f"extrinsics: expected shape (4, 4), got {extrinsics.shape}")
    if convention not in CAMERA_CONVENTIONS:
        raise PointCloudError(f"convention: expected one of {CAMERA_CONVENTIONS}, got {convention!r}")
    if rgb is not None and np.shape(rgb) != depth.shape + (3,):
        raise PointCloudError(f"rgb: expected shape {depth.shape + (3,)}, got {np.shape(rgb)}")

    rows, cols = np.indices(depth.shape)
    valid = np.isfinite(depth) & (depth > 0) & (depth <= max_depth)
    z = depth[valid]
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    x = (cols[valid] - cx) * z / fx
    y = (rows[valid] - cy) * z / fy
    camera_points = np.stack([x, y, z], axis=-1)
    if convention == "opengl":
        camera_points = camera_points * np.array([1.0, -1.0, -1.0])
    world = camera_points @ extrinsics[:3, :3].T + extrinsics[:3, 3]
    world = world.astype(np.float32)
    if rgb is None:
        return world
    colours = np.asarray(rgb)[valid].astype(np.float32) / 255.0
    return np.concatenate([world, colours], axis=-1)


def crop_to_box(points: np.ndarray, low, high) -> np.ndarray:
    """Keeps the points whose xyz lies inside the axis-aligned box [low, high].

    Args:
      points: (N, C) float32.
      low, high: (3,) box corners, world frame.
    Returns:
      (M, C) float32, M <= N, order kept.
    """
    low = np.asarray(low, dtype=np.float32)
    high = np.asarray(high, dtype=np.float32)
    if low.shape != (3,) or high.shape != (3,):
        raise PointCloudError(f"crop box: expected corners of shape (3,), got {low.shape} and {high.shape}")
    if np.any(low > high):
        raise PointCloudError(f"crop box: low {low.tolist()} exceeds high {high.tolist()}")
    xyz = points[:, :3]
    inside = np.all((xyz >= low) & (xyz <= high), axis=-1)
    return points[inside]


def farthest_point_indices(xyz: np.ndarray, num_points: int, rng: np.random.Generator) -> np.ndarray:
    """Greedy farthest-point sampling from a random start point.

    Exact: the same indices as the textbook loop (start, then repeatedly the
    point of largest float32 squared distance to the chosen set, the first such
    index on ties), computed by `farthest_point_indices_from`.

    Args:
      xyz: (M, 3) float, M >= num_points, finite.
      num_points: P, how many indices to pick.
      rng: picks the start point (one `rng.integers(M)` draw).
    Returns:
      (P,) int64 indices into xyz, all distinct.
    """
    return farthest_point_indices_from(xyz, num_points, int(rng.integers(len(xyz))))


def farthest_point_indices_from(xyz: np.ndarray, num_points: int, start: int) -> np.ndarray:
    """Farthest-point sampling from a given start index (see `farthest_point_indices`).

    Args:
      xyz: (M, 3) float, M >= num_points, finite.
      num_points: P.
      start: index of the first point, 0 <= start < M.
    Returns:
      (P,) int64 indices into xyz, chosen[0] = start.
    """
    xyz = np.ascontiguousarray(np.asarray(xyz, np.float32)[:, :3])
    if not 0 < num_points <= len(xyz):
        raise PointCloudError(f"farthest-point sampling: cannot pick {num_points} of {len(xyz)} points")
    if not 0 <= start < len(xyz):
        raise PointCloudError(f"farthest-point sampling: start {start} outside the {len(xyz)} points")
    # Imported here: numba takes a while to import, and most users of this module never sample.
    from pointvla_jax.core.farthest_point_kernel import farthest_point_indices_kernel

    return farthest_point_indices_kernel(xyz, num_points, start)


def sample_points(points: np.ndarray, num_points: int, method: str, rng: np.random.Generator) -> np.ndarray:
    """Samples a fixed number of points, uniformly or by farthest-point sampling.

    With fewer than `num_points` points, all are kept (first, in order) and the
    rest are drawn again uniformly with replacement (duplicates do not change a
    max-pooled encoder; `preprocess_point_cloud`'s mask marks them too).

    Args:
      points: (M, C) float32, M >= 1.
      num_points: P.
      method: "uniform" or "farthest".
      rng: the only source of randomness.
    Returns:
      (P, C) float32.
    """
    if method not in SAMPLING_METHODS:
        raise PointCloudError(f"sampling method: expected one of {SAMPLING_METHODS}, got {method!r}")
    count = points.shape[0]
    if count == 0:
        raise PointCloudError("cannot sample from an empty point cloud")
    if count < num_points:
        extra = rng.integers(count, size=num_points - count)
        indices = np.concatenate([np.arange(count), extra])
    elif method == "uniform":
        indices = rng.choice(count, size=num_points, replace=False)
    else:
        indices = farthest_point_indices(points[:, :3], num_points, rng)
    return points[indices]


def preprocess_point_cloud(
    points: np.ndarray,
    crop_low,
    crop_high,
    num_points: int,
    point_dim: int,
    method: str,
    seed,
    name: str = "point cloud",
) -> tuple[np.ndarray, np.ndarray]:
    """Crop to the workspace box, then sample to a fixed count: what the model sees.

    The training pipeline calls this on every sample, so a policy or simulator
    that calls it on a live cloud with the training config's values gets exactly
    the preprocessing the model was trained with.

    Args:
      points: (N, 3) or (N, 6) float raw point cloud.
      crop_low, crop_high: (3,) workspace box corners.
      num_points: P.
      point_dim: 3 (xyz) or 6 (xyz + rgb); 3 drops the colours of a (N, 6) cloud.
      method: "uniform" or "farthest".
      seed: an int, a sequence of ints or a `np.random.Generator` (used as is).
      name: names the cloud in error messages.
    Returns:
      points (P, point_dim) float32, and mask (P,) bool: False on the repeats
      that pad a cropped cloud of fewer than P points (the model's `points_mask`).
    Raises:
      PointCloudError: bad input, rgb asked of an xyz cloud; EmptyPointCloudError (a PointCloudError):
        no point, or nothing inside the box.
    """
    points = check_point_cloud(np.asarray(points), name=name)
    if point_dim not in POINT_DIMS:
        raise PointCloudError(f"point_dim: expected 3 or 6, got {point_dim}")
    if point_dim > points.shape[1]:
        raise PointCloudError(f"{name}: point_dim {point_dim} asked of a cloud with {points.shape[1]} channels")
    if method not in SAMPLING_METHODS:
        raise PointCloudError(f"sampling method: expected one of {SAMPLING_METHODS}, got {method!r}")
    cropped = crop_to_box(points[:, :point_dim], crop_low, crop_high)
    if cropped.shape[0] == 0:
        raise EmptyPointCloudError(
            f"{name}: empty after the crop to the workspace box "
            f"low={format_corner(crop_low)} high={format_corner(crop_high)} "
            f"({points.shape[0]} points before)"
        )
    sampled = sample_points(cropped, num_points, method, np.random.default_rng(seed))
    return sampled, np.arange(num_points) < cropped.shape[0]


def format_corner(corner) -> str:
    return "[" + ", ".join(f"{float(v):g}" for v in np.asarray(corner).ravel()) + "]"
