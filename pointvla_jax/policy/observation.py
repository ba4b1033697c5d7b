"""One robot observation → one row of model inputs, exactly as the training pipeline made them.

    row = observation_row(observation, spec, state_dim, point_seed)   # checks everything first

An observation is a dict:
  state        float (state_dim,), robot units (any float dtype; finite)
  images       {camera: image} for exactly the policy's cameras: uint8 (H, W, 3), or (3, H, W) (openpi's
               clients), or float in [0, 1] of either layout (scaled by 255 and rounded); may be left out by
               a policy without cameras (the state-only reference)
  prompt       str, the instruction
  point_cloud  float (N, 3) or (N, 6), world frame (iff the policy reads point clouds)
  point_mask   bool (N,), optional: False on entries that are not points (dropped before the crop)
  depth        {camera: uint16 (H, W) raw units or float32 (H, W) metres}, in place of point_cloud, for a
               policy whose export describes its depth cameras (`PointCloudSpec.depth`): the cloud is
               built by that `DepthPipeline` (deprojection with the lens model, base frame, crop, the
               self-filter posed by `state`, sampling), as the training data's conversion built it; a
               point_dim-6 policy takes the colours from `images` of the same camera names
A cloud with no point inside the workspace box raises `EmptyPointCloudError`, or with
`empty_point_cloud="no_points"` becomes an all-False mask (the injector adds nothing: a 2D-only row).
Any other key is refused, as the server refuses it: a misspelt `points_mask` must not pass as an
unmasked cloud. Anything wrong raises a ValueError naming the key and what was expected.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from pointvla_jax.core.points import EmptyPointCloudError, no_points, preprocess_point_cloud
from pointvla_jax.data.text import as_text
from pointvla_jax.policy.export import PolicySpec

OBSERVATION_KEYS = ("state", "images", "prompt", "point_cloud", "point_mask", "depth")


def _error(key: str, expected: str, got: str) -> ValueError:
    return ValueError(f"observation[{key!r}]: expected {expected}, got {got}")


def _describe(value) -> str:
    if isinstance(value, np.ndarray):
        return f"{value.dtype} array of shape {value.shape}"
    return type(value).__name__


def check_state(value, state_dim: int) -> np.ndarray:
    state = np.asarray(value) if not isinstance(value, (str, bytes, Mapping)) else value
    if not isinstance(state, np.ndarray) or state.shape != (state_dim,) or not np.issubdtype(state.dtype, np.number):
        raise _error("state", f"a float array of shape ({state_dim},)", _describe(state))
    if not np.all(np.isfinite(state)):
        raise _error("state", "finite values", f"NaN or inf at {np.flatnonzero(~np.isfinite(state)).tolist()}")
    return state.astype(np.float32)


def check_image(image, key: str) -> np.ndarray:
    """An image as the processor takes it, uint8 (H, W, 3), from uint8 or [0, 1] float, (H, W, 3) or (3, H, W).

    The one image check of the inference path: the policy's, and the server's for what clients send.
    Raises ValueError naming `key` (e.g. "observation['images.top']") and what is wrong.
    """
    image = np.asarray(image)
    if image.ndim != 3 or 3 not in (image.shape[0], image.shape[-1]):
        raise ValueError(f"{key}: expected an RGB image of shape (H, W, 3) or (3, H, W), got {_describe(image)}")
    if 0 in image.shape:  # would pass as a black image of the camera's size after the resize
        raise ValueError(f"{key}: an empty image ({_describe(image)}): the camera sent no pixels")
    if image.shape[-1] != 3:  # channels first
        image = np.moveaxis(image, 0, -1)
    if image.dtype == np.uint8:
        return np.ascontiguousarray(image)
    if image.dtype.kind != "f":
        raise ValueError(f"{key}: expected uint8, or float in [0, 1], got {_describe(image)}")
    if not np.all(np.isfinite(image)):
        raise ValueError(f"{key}: contains NaN or inf")
    low, high = float(image.min(initial=0.0)), float(image.max(initial=0.0))
    if low < 0.0 or high > 1.0:
        raise ValueError(f"{key}: a float image must lie in [0, 1], got values in [{low:.3g}, {high:.3g}] "
                         f"(send uint8 for 0..255)")
    return np.round(image * 255.0).astype(np.uint8)


def check_images(value, spec: PolicySpec) -> dict[str, np.ndarray]:
    cameras = list(spec.cameras)
    if not isinstance(value, Mapping):
        raise _error("images", f"a dict camera → uint8 (H, W, 3) image for cameras {cameras}", _describe(value))
    missing = [c for c in cameras if c not in value]
    unknown = [c for c in value if c not in spec.cameras]
    if missing or unknown:
        raise _error("images", f"exactly the cameras {cameras}",
                     f"missing {missing}, unknown {unknown}")
    images = {}
    for camera in cameras:
        image = check_image(value[camera], f"observation['images.{camera}']")
        # Without a processor size the image processor's own resize sets the token count: the size must be
        # the one the model was trained on, or the prompt would outgrow max_length.
        expected = spec.image_size if spec.cameras[camera] is None else None
        if expected is not None and tuple(image.shape[:2]) != tuple(expected):
            raise _error(f"images.{camera}", f"shape ({expected[0]}, {expected[1]}, 3), the training size",
                         _describe(image))
        images[camera] = image
    return images


def check_prompt(value) -> str:
    if isinstance(value, (bytes, np.bytes_)):
        value = as_text(value)
    if not isinstance(value, str):
        raise _error("prompt", "a str (the instruction)", _describe(value))
    return value


def depth_points(observation: Mapping, pipeline, state: np.ndarray, seed) -> tuple[np.ndarray, np.ndarray]:
    """The (P, C) float32 cloud and (P,) bool mask of `observation["depth"]` through the policy's
    `DepthPipeline` (the self-filter posed by the checked (S,) float32 `state`)."""
    depth = observation["depth"]
    if not isinstance(depth, Mapping):
        raise _error("depth", f"a dict camera → (H, W) uint16 or float32 frame for cameras "
                     f"{list(pipeline.camera_names)}", _describe(depth))
    rgb = None
    if pipeline.point_dim == 6:
        images = observation.get("images") or {}
        rgb = {c: check_image(images[c], f"observation['images.{c}']") for c in pipeline.camera_names
               if c in images}
    return pipeline(depth, joint_state=state, rgb=rgb, seed=seed, where="observation['depth']")


def preprocess_points(observation: Mapping, spec: PolicySpec, seed, empty_point_cloud: str = "error",
                      depth_pipeline=None, state: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The (P, point_dim) float32 cloud and (P,) bool mask the model reads (crop, then sample; `seed` seeds it),
    from `point_cloud`, or from `depth` through `depth_pipeline` (the export's; `state` poses its self-filter).
    A cloud with nothing inside the crop raises EmptyPointCloudError, or ("no_points") gives `no_points`."""
    points_spec = spec.point_cloud
    if "depth" in observation:
        if "point_cloud" in observation or "point_mask" in observation:
            raise ValueError("observation: give either 'depth' (frames the policy turns into its cloud) or "
                             "'point_cloud', not both")
        if depth_pipeline is None:
            raise _error("depth", "no depth frames: this policy's export describes no depth cameras (its "
                         "data's clouds were not made from a calibration); send 'point_cloud', or load it with "
                         "Policy.load(..., calibration=FILE)", "depth frames")
        return depth_points(observation, depth_pipeline, state, seed)
    if "point_cloud" not in observation:
        also = (f", or 'depth' frames of cameras {list(depth_pipeline.camera_names)}" if depth_pipeline else "")
        raise ValueError(f"observation['point_cloud']: missing; this policy reads a float (N, 3) or (N, 6) cloud "
                         f"(point_dim {points_spec.point_dim}) in the world frame{also}")
    points = np.asarray(observation["point_cloud"])
    if points.ndim != 2 or points.shape[1] not in (3, 6) or not np.issubdtype(points.dtype, np.floating):
        raise _error("point_cloud", "a float array of shape (N, 3) or (N, 6)", _describe(points))
    mask = observation.get("point_mask")
    if mask is not None:
        mask = np.asarray(mask)
        if mask.dtype != bool or mask.shape != points.shape[:1]:
            raise _error("point_mask", f"a bool array of shape ({points.shape[0]},)", _describe(mask))
        points = points[mask]
    try:
        return preprocess_point_cloud(points, points_spec.crop_low, points_spec.crop_high, points_spec.num_points,
                                      points_spec.point_dim, points_spec.sampling, seed,
                                      name="observation['point_cloud']")
    except EmptyPointCloudError as error:
        if empty_point_cloud != "no_points":
            raise EmptyPointCloudError(f"{error}; where nothing in the box is a real scene, "
                                       "empty_point_cloud='no_points' reads it as a 2D-only row") from None
        return no_points(points_spec.num_points, points_spec.point_dim)


def example_observation(metadata: Mapping, seed: int = 0, prompt: str = "pick up the object") -> dict:
    """A valid observation for a policy's `metadata` (warm-up, benchmarks, tests): random uint8 (H, W, 3) images
    at the cameras' sizes, a float32 (state_dim,) state in [-0.5, 0.5] (robot units) and, when the policy reads
    one, a float32 (2 * num_points, point_dim) cloud inside the crop box (colours in [0, 1])."""
    open_sizes = sorted(c for c, size in metadata["cameras"].items() if not size)
    if open_sizes:
        raise ValueError(f"cameras {open_sizes} have no fixed size in the policy's metadata (the export leaves "
                         f"the image size to the image processor): there is no single observation shape")
    rng = np.random.default_rng(seed)
    observation = {"images": {c: rng.integers(0, 256, (*size, 3), dtype=np.uint8)
                              for c, size in metadata["cameras"].items()},
                   "state": rng.uniform(-0.5, 0.5, metadata["state_dim"]).astype(np.float32), "prompt": prompt}
    points = metadata.get("point_cloud")
    if points is not None:
        xyz = rng.uniform(np.asarray(points["crop_low"]), np.asarray(points["crop_high"]),
                          (2 * int(points["num_points"]), 3))
        colours = rng.uniform(0.0, 1.0, (xyz.shape[0], int(points["point_dim"]) - 3))
        observation["point_cloud"] = np.concatenate([xyz, colours], -1).astype(np.float32)
    return observation


def observation_row(observation: Mapping, spec: PolicySpec, state_dim: int, point_seed,
                    empty_point_cloud: str = "error", depth_pipeline=None) -> dict:
    """The checked observation as the raw row `policy_batch` reads: images {camera: (H, W, 3)},
    language_instruction str, state (S,) float32 in robot units, point_cloud (P, C) and point_mask (P,)
    (`empty_point_cloud`, `depth_pipeline`: see `preprocess_points`)."""
    if not isinstance(observation, Mapping):
        raise ValueError(f"an observation is a dict with state, images, prompt; got {_describe(observation)}")
    unknown = sorted(str(key) for key in observation if key not in OBSERVATION_KEYS)
    if unknown:
        raise ValueError(f"observation: unknown key(s) {unknown}; expected some of {list(OBSERVATION_KEYS)}")
    needed = ["state", "images", "prompt"] if spec.cameras else ["state", "prompt"]
    missing = [key for key in needed if key not in observation]
    if missing:
        raise ValueError(f"observation: missing key(s) {missing}; it has {sorted(observation)}")
    row = {"images": check_images(observation.get("images", {}), spec), "language_instruction": check_prompt(
        observation["prompt"]), "state": check_state(observation["state"], state_dim)}
    if spec.point_cloud is not None:
        row["point_cloud"], row["point_mask"] = preprocess_points(
            observation, spec, point_seed, empty_point_cloud, depth_pipeline, row["state"])
    return row
