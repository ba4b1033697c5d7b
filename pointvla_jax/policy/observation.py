"""One robot observation → one row of model inputs, exactly as the training pipeline made them.

    row = observation_row(observation, spec, state_dim, point_seed)   # checks everything first

An observation is a dict:
  state        float (state_dim,), robot units (any float dtype; finite)
  images       {camera: uint8 (H, W, 3)} for exactly the policy's cameras ((3, H, W) is accepted too);
               may be left out by a policy without cameras (the state-only reference)
  prompt       str, the instruction
  point_cloud  float (N, 3) or (N, 6), world frame (iff the policy reads point clouds)
  point_mask   bool (N,), optional: False on entries that are not points (dropped before the crop)
Other keys are ignored. Anything wrong raises a ValueError naming the key and what was expected.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from pointvla_jax.core.points import preprocess_point_cloud
from pointvla_jax.data.text import as_text
from pointvla_jax.policy.export import PolicySpec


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
        image = np.asarray(value[camera])
        if image.ndim == 3 and image.shape[0] == 3 and image.shape[-1] != 3:
            image = np.moveaxis(image, 0, -1)  # openpi's clients send (3, H, W)
        if image.ndim != 3 or image.shape[-1] != 3 or image.dtype != np.uint8:
            raise _error(f"images.{camera}", "a uint8 array of shape (H, W, 3)", _describe(image))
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


def preprocess_points(observation: Mapping, spec: PolicySpec, seed) -> tuple[np.ndarray, np.ndarray]:
    """The (P, point_dim) float32 cloud and (P,) bool mask the model reads (crop, then sample; `seed` seeds it)."""
    points_spec = spec.point_cloud
    if "point_cloud" not in observation:
        raise ValueError(f"observation['point_cloud']: missing; this policy reads a float (N, 3) or (N, 6) cloud "
                         f"(point_dim {points_spec.point_dim}) in the world frame")
    points = np.asarray(observation["point_cloud"])
    if points.ndim != 2 or points.shape[1] not in (3, 6) or not np.issubdtype(points.dtype, np.floating):
        raise _error("point_cloud", "a float array of shape (N, 3) or (N, 6)", _describe(points))
    mask = observation.get("point_mask")
    if mask is not None:
        mask = np.asarray(mask)
        if mask.dtype != bool or mask.shape != points.shape[:1]:
            raise _error("point_mask", f"a bool array of shape ({points.shape[0]},)", _describe(mask))
        points = points[mask]
    return preprocess_point_cloud(points, points_spec.crop_low, points_spec.crop_high, points_spec.num_points,
                                  points_spec.point_dim, points_spec.sampling, seed, name="observation['point_cloud']")


def observation_row(observation: Mapping, spec: PolicySpec, state_dim: int, point_seed) -> dict:
    """The checked observation as the raw row `policy_batch` reads: images {camera: (H, W, 3)},
    language_instruction str, state (S,) float32 in robot units, point_cloud (P, C) and point_mask (P,)."""
    if not isinstance(observation, Mapping):
        raise ValueError(f"an observation is a dict with state, images, prompt; got {_describe(observation)}")
    needed = ["state", "images", "prompt"] if spec.cameras else ["state", "prompt"]
    missing = [key for key in needed if key not in observation]
    if missing:
        raise ValueError(f"observation: missing key(s) {missing}; it has {sorted(observation)}")
    row = {"images": check_images(observation.get("images", {}), spec), "language_instruction": check_prompt(
        observation["prompt"]), "state": check_state(observation["state"], state_dim)}
    if spec.point_cloud is not None:
        row["point_cloud"], row["point_mask"] = preprocess_points(observation, spec, point_seed)
    return row
