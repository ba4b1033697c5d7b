"""Episodes as explicit numpy data: validation, depth → point clouds, RLDS examples.

An episode (what the writer takes; `T` steps) is a dict:

  images:   {camera: uint8 (T, H, W, 3)}
  state:    float (T, state_dim)
  action:   float (T, action_dim)
  language_instruction: str, or a sequence of T str (one per step)
  reasoning: optional; str or a sequence of T str
  file_path: str, where the episode came from (episode metadata)
  point_cloud: optional; float (T, N, C) or a sequence of T float (N_t, C)
  or, instead of point_cloud, per camera depth to back-project:
    depth:      {camera: float (T, H, W)} metric depth
    intrinsics: {camera: float (3, 3)}
    extrinsics: {camera: float (4, 4) camera-to-world, or (T, 4, 4) per step}
    camera_convention: "opencv" (default) or "opengl"
  or, for a calibration file's depth pipeline (`validate_episode(..., depth_pipeline=)`):
    depth:      {camera: uint16 (T, H, W) raw units or float (T, H, W) metres} of its cameras

A dataset without point clouds (spec.point_dim == 0) must not carry them.
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping, Sequence

import numpy as np

from pointvla_jax.core.points import PointCloudError, check_point_cloud, depth_to_points
from pointvla_jax.data.features import IMAGE_PREFIX, DatasetSpec
from pointvla_jax.data.text import as_text


class EpisodeError(ValueError):
    """An episode that cannot be written; the message names the episode and the problem."""


def _per_step_strings(value, length: int, key: str, where: str) -> list[str]:
    if value is None:
        return [""] * length
    if isinstance(value, (bytes, np.bytes_, str)):
        return [as_text(value)] * length
    values = [as_text(v) if isinstance(v, (bytes, np.bytes_)) else v for v in value]
    if len(values) != length:
        raise EpisodeError(f"{where}: {key} has {len(values)} entries for {length} steps")
    if not all(isinstance(v, str) for v in values):
        raise EpisodeError(f"{where}: {key} must be strings")
    return values


def _float_array(value, key: str, dim: int, length: int | None, where: str) -> np.ndarray:
    array = np.asarray(value)
    if not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
        raise EpisodeError(f"{where}: {key} must be numeric, got dtype {array.dtype}")
    if array.ndim != 2 or array.shape[1] != dim:
        raise EpisodeError(f"{where}: {key} must have shape (T, {dim}), got {array.shape}")
    if length is not None and array.shape[0] != length:
        raise EpisodeError(f"{where}: {key} has {array.shape[0]} steps, expected {length}")
    if not np.all(np.isfinite(array)):
        raise EpisodeError(f"{where}: {key} contains NaN or inf")
    return array.astype(np.float32)


def point_clouds_from_depth(episode: Mapping, cameras: Sequence[str], point_dim: int) -> list[np.ndarray]:
    """Back-projects every camera's depth and merges the clouds, per step.

    Args:
      episode: holds `depth`, `intrinsics`, `extrinsics` (see the module doc),
        and `images` when point_dim is 6 (the colours come from them).
      cameras: the cameras to use; each must have depth.
      point_dim: 3 or 6.
    Returns:
      T arrays of shape (N_t, point_dim) float32, world frame.
    """
    where = str(episode.get("file_path", "episode"))
    depth, intrinsics, extrinsics = (episode.get(k) for k in ("depth", "intrinsics", "extrinsics"))
    if depth is None or intrinsics is None or extrinsics is None:
        raise EpisodeError(f"{where}: depth back-projection needs depth, intrinsics and extrinsics")
    convention = episode.get("camera_convention", "opencv")
    missing = [c for c in cameras if c not in depth or c not in intrinsics or c not in extrinsics]
    if missing:
        raise EpisodeError(f"{where}: no depth/intrinsics/extrinsics for cameras {missing}")
    if point_dim == 6:
        uncoloured = [c for c in cameras if c not in episode["images"]]
        if uncoloured:
            raise EpisodeError(f"{where}: rgb point clouds need images of depth cameras {uncoloured}")
    length = len(depth[cameras[0]])
    clouds = []
    for t in range(length):
        per_camera = []
        for cam in cameras:
            pose = np.asarray(extrinsics[cam])
            pose = pose[t] if pose.ndim == 3 else pose
            rgb = episode["images"][cam][t] if point_dim == 6 else None
            try:
                per_camera.append(
                    depth_to_points(depth[cam][t], intrinsics[cam], pose, rgb=rgb, convention=convention)
                )
            except PointCloudError as e:
                raise EpisodeError(f"{where}: camera {cam} step {t}: {e}") from e
        clouds.append(np.concatenate(per_camera, axis=0))
    return clouds


def clouds_from_depth_pipeline(episode: Mapping, pipeline, state: np.ndarray, images: Mapping, where: str
                               ) -> list[np.ndarray]:
    """Each step's cloud of `episode["depth"]` ({camera: (T, H, W) uint16 or float}) through a
    `core.depth_pipeline.DepthPipeline`, its self-filter posed by that step's (S,) state: T float32
    (n_t, point_dim) arrays, the sampled points without their padding repeats (n_t <= num_points). The
    sampling seed is (CRC-32 of the episode's file path, step): a conversion is reproducible."""
    from pointvla_jax.core.points import EmptyPointCloudError

    depth = episode.get("depth")
    if not isinstance(depth, Mapping):
        raise EpisodeError(f"{where}: the calibration's cameras {list(pipeline.camera_names)} need raw depth frames")
    length = len(state)
    for camera in pipeline.camera_names:
        if camera in depth and len(depth[camera]) != length:
            raise EpisodeError(f"{where}: depth[{camera!r}] has {len(depth[camera])} frames, expected {length}")
    file_seed = zlib.crc32(where.encode())
    clouds = []
    for t in range(length):
        frames = {c: depth[c][t] for c in depth}
        rgb = {c: images[c][t] for c in pipeline.camera_names if c in images} if pipeline.point_dim == 6 else None
        try:
            points, mask = pipeline(frames, joint_state=state[t], rgb=rgb, seed=(file_seed, t),
                                    where=f"{where}: step {t}")
        except (EmptyPointCloudError, ValueError) as error:
            raise EpisodeError(str(error)) from None
        clouds.append(points[mask])
    return clouds


def validate_episode(episode: Mapping, spec: DatasetSpec, depth_pipeline=None) -> dict:
    """Checks an episode against the spec and returns it in canonical form.

    Args:
      episode: see the module doc.
      spec: the dataset it is written to.
      depth_pipeline: a `core.depth_pipeline.DepthPipeline`: the clouds are made from `episode["depth"]`
        (raw frames of its cameras) with it (`clouds_from_depth_pipeline`); None: `point_cloud`, or depth
        with per-episode intrinsics.
    Returns:
      dict with images {cam: uint8 (T, H, W, 3)}, state float32 (T, S), action
      float32 (T, A), point_cloud (list of T float32 (N_t, C)) or None,
      language_instruction and reasoning (lists of T str), file_path str.
    Raises:
      EpisodeError: naming the episode and what is wrong (missing key, length
        mismatch, wrong shape or dtype, NaN, empty point cloud, ...).
    """
    where = str(episode.get("file_path", "") or "episode")
    for key in ("images", "state", "action", "language_instruction"):
        if key not in episode:
            raise EpisodeError(f"{where}: missing key {key!r}")
    state = _float_array(episode["state"], "state", spec.state_dim, None, where)
    length = state.shape[0]
    if length == 0:
        raise EpisodeError(f"{where}: episode has no steps")
    action = _float_array(episode["action"], "action", spec.action_dim, length, where)

    images = episode["images"]
    if set(images) != set(spec.cameras):
        raise EpisodeError(f"{where}: cameras {sorted(images)} do not match the dataset's {sorted(spec.cameras)}")
    checked_images = {}
    for cam in spec.cameras:
        image = np.asarray(images[cam])
        expected = (length, *spec.image_size, 3)
        if image.shape != expected:
            raise EpisodeError(f"{where}: images[{cam!r}] has shape {image.shape}, expected {expected}")
        if image.dtype != np.uint8:
            raise EpisodeError(f"{where}: images[{cam!r}] must be uint8, got {image.dtype}")
        checked_images[cam] = image

    point_cloud = None
    if spec.has_point_cloud:
        if depth_pipeline is not None:
            raw = clouds_from_depth_pipeline(episode, depth_pipeline, state, checked_images, where)
        elif episode.get("point_cloud") is not None:
            raw = episode["point_cloud"]
        elif episode.get("depth") is not None:
            raw = point_clouds_from_depth(episode, list(episode["depth"]), spec.point_dim)
        else:
            raise EpisodeError(f"{where}: the dataset has point clouds; give point_cloud or depth")
        if len(raw) != length:
            raise EpisodeError(f"{where}: point_cloud has {len(raw)} steps, expected {length}")
        point_cloud = []
        for t, cloud in enumerate(raw):
            try:
                cloud = check_point_cloud(cloud, name=f"{where}: point_cloud step {t}")
            except PointCloudError as e:
                raise EpisodeError(str(e)) from e
            if cloud.shape[1] != spec.point_dim:
                raise EpisodeError(
                    f"{where}: point_cloud step {t} has {cloud.shape[1]} channels, expected {spec.point_dim}"
                )
            if cloud.shape[0] == 0:
                raise EpisodeError(f"{where}: point_cloud step {t} is empty")
            point_cloud.append(cloud)
    elif episode.get("point_cloud") is not None:
        raise EpisodeError(f"{where}: point_cloud given but the dataset spec has point_dim 0")

    return {
        "images": checked_images,
        "state": state,
        "action": action,
        "point_cloud": point_cloud,
        "language_instruction": _per_step_strings(
            episode["language_instruction"], length, "language_instruction", where
        ),
        "reasoning": _per_step_strings(episode.get("reasoning"), length, "reasoning", where),
        "file_path": str(episode.get("file_path", "")),
    }


def episode_to_example(episode: Mapping) -> dict:
    """Turns a validated episode (`validate_episode`'s output) into a TFDS example dict."""
    length = episode["state"].shape[0]
    steps = []
    for t in range(length):
        observation = {f"{IMAGE_PREFIX}{cam}": image[t] for cam, image in episode["images"].items()}
        observation["state"] = episode["state"][t]
        if episode["point_cloud"] is not None:
            observation["point_cloud"] = episode["point_cloud"][t]
        last = t == length - 1
        steps.append(
            {
                "observation": observation,
                "action": episode["action"][t],
                "language_instruction": episode["language_instruction"][t],
                "reasoning": episode["reasoning"][t],
                "is_first": t == 0,
                "is_last": last,
                # Demonstrations end where the task is done, so the last step is terminal.
                "is_terminal": last,
            }
        )
    return {"steps": steps, "episode_metadata": {"file_path": episode["file_path"]}}
