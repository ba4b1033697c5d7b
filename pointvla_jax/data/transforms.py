"""Pure tf.data transforms: RLDS episode → trajectory → frames → model-ready frames.

Trajectory transforms map a whole episode (leading axis T, still holding
encoded images and point clouds) to a trajectory dict; the pipeline then
splits it into frames, shuffles them, and applies frame transforms (decode,
resize, crop and sample the points). Each transform is a function of its
input and explicit arguments only, so they compose in any order the pipeline
chooses (the Octo convention).

Trajectory dict (T steps, after `restructure_episode` and `chunk_actions`; `subsample_frames`
then keeps every stride-th step, T -> ceil(T / stride)):
  images:  {cam: string (T,)}  encoded PNG/JPEG
  point_cloud: string (T,)     serialised float32 (N, C) (only with point clouds)
  state:   float32 (T, S)
  actions: float32 (T, K, A)   action chunk from every step, K = chunk_size
  is_pad:  bool (T, K)         chunk entries past the episode end
  language_instruction, reasoning: string (T,)
  step_index: int32 (T,)       the step's position in its episode (kept by `subsample_frames`)
  file_path: string (T,)       the episode's metadata, repeated
"""

from __future__ import annotations

import logging

import numpy as np
import tensorflow as tf

from pointvla_jax.core.points import preprocess_point_cloud
from pointvla_jax.data.normalization import normalize


def restructure_episode(episode: dict, keys, cameras) -> dict:
    """Flattens an RLDS episode (steps decoded with SkipDecoding) into a trajectory dict.

    Args:
      episode: one TFDS example of an RLDS dataset.
      keys: the dataset's `key_map.DatasetKeys` (which observation / step entries to read).
      cameras: the cameras to keep, in batch order (a subset of keys.cameras).
    """
    steps = episode["steps"]
    observation = steps["observation"]
    length = tf.shape(steps[keys.action])[0]
    image_keys = dict(keys.images)
    reasoning = steps[keys.reasoning] if keys.reasoning else tf.fill([length], "")
    trajectory = {
        "images": {cam: observation[image_keys[cam]] for cam in cameras},
        "state": tf.cast(observation[keys.state], tf.float32),
        "action": tf.cast(steps[keys.action], tf.float32),
        "language_instruction": steps[keys.language],
        "reasoning": reasoning,
        "step_index": tf.range(length, dtype=tf.int32),
        "file_path": tf.fill([length], _file_path(episode)),
    }
    if keys.has_point_cloud:
        trajectory["point_cloud"] = observation[keys.point_cloud]
    return trajectory


def _file_path(episode: dict):
    """The episode's `episode_metadata/file_path`, or "" where a dataset (e.g. an Open-X one) has none."""
    metadata = episode.get("episode_metadata", {})
    return metadata["file_path"] if "file_path" in metadata else tf.constant("")


def chunk_actions(trajectory: dict, chunk_size: int) -> dict:
    """Replaces action (T, A) by the chunk starting at every step.

    actions[t, k] = action[min(t + k, T - 1)]: past the end the last action is
    repeated (a harmless target for the sampler) and is_pad[t, k] = t + k >= T
    marks it so the loss ignores it.
    """
    trajectory = dict(trajectory)
    action = trajectory.pop("action")
    length = tf.shape(action)[0]
    index = tf.range(length)[:, None] + tf.range(chunk_size)[None, :]
    trajectory["is_pad"] = index >= length
    trajectory["actions"] = tf.gather(action, tf.minimum(index, length - 1))
    return trajectory


def subsample_frames(trajectory: dict, stride: int) -> dict:
    """Keeps the observations of steps 0, stride, 2·stride, ... of a trajectory (every (T, ...) entry).

    Run after `chunk_actions`: the chunk of a kept step t is still action[t : t + K] at the
    recorded rate (and is_pad where t + k >= T), so the policy sees fewer, less correlated
    frames per epoch while it learns to predict at the robot's control rate. `step_index`
    keeps the step's position in the episode. stride 1 returns the trajectory unchanged.
    """
    if stride == 1:
        return trajectory
    length = tf.shape(trajectory["state"])[0]
    kept = tf.range(0, length, stride)
    return tf.nest.map_structure(lambda entry: tf.gather(entry, kept), trajectory)


def normalize_trajectory(trajectory: dict, stats: dict, methods: dict[str, str]) -> dict:
    """Normalises state and actions with a dataset's statistics (`normalization.normalize`);
    `methods` is {"state": method, "action": method} (`normalization.normalization_methods`)."""
    trajectory = dict(trajectory)
    trajectory["state"] = normalize(trajectory["state"], stats["state"], methods["state"])
    trajectory["actions"] = normalize(trajectory["actions"], stats["action"], methods["action"])
    return trajectory


def trajectory_to_frames(trajectory: dict) -> tf.data.Dataset:
    """One element per step: every (T, ...) entry becomes (...)."""
    return tf.data.Dataset.from_tensor_slices(trajectory)


def decode_images(frame: dict, image_size) -> dict:
    """Decodes every camera image and resizes it.

    Args:
      frame: with images {cam: string ()} (encoded) or {cam: uint8 (H, W, 3)}.
      image_size: (H, W) output size, or None to keep the stored size.
    Returns:
      frame with images {cam: uint8 (H, W, 3)}. Images already of the target
      size are passed through untouched (bit-exact).
    """
    frame = dict(frame)
    images = {}
    for cam, encoded in frame["images"].items():
        # Datasets of other schemas may store raw uint8 (H, W, 3) tensors instead of PNG/JPEG bytes.
        if encoded.dtype == tf.string:
            image = tf.io.decode_image(encoded, channels=3, expand_animations=False)
        else:
            image = tf.ensure_shape(encoded, (None, None, 3))
        if image_size is not None:
            image = _resize(image, tuple(image_size))
        images[cam] = image
    frame["images"] = images
    return frame


def _resize(image, size):
    def resize():
        resized = tf.image.resize(image, size, method="bilinear", antialias=True)
        return tf.cast(tf.clip_by_value(tf.round(resized), 0, 255), tf.uint8)

    same = tf.reduce_all(tf.shape(image)[:2] == tf.constant(size))
    image = tf.cond(same, lambda: image, resize)
    return tf.ensure_shape(image, (*size, 3))


class _QuietTfdsDtypeDeprecation(logging.Filter):
    """Drops TFDS's warning that `FeatureConnector.dtype` is deprecated, which TFDS's own
    `Tensor.decode_example` (tensorflow-datasets 4.9) sets off whenever it decodes a bytes-encoded
    tensor such as the point clouds: it reads its deprecated `self.dtype` there. This project reads
    only `np_dtype` and `tf_dtype`; any other TFDS warning still shows."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("`FeatureConnector.dtype` is deprecated")


_QUIET_TFDS_DTYPE_DEPRECATION = _QuietTfdsDtypeDeprecation()


def process_point_cloud(
    frame: dict,
    point_feature,
    point_config,
    seed: tf.Tensor,
) -> dict:
    """Decodes the stored point cloud, crops it to the workspace box, samples a fixed count.

    The crop and sampling are `pointvla_jax.core.points.preprocess_point_cloud`, the
    function inference and simulation call too, run through `tf.numpy_function`:
    its farthest-point kernel releases the GIL, so parallel map calls overlap.

    Args:
      frame: with point_cloud string () (serialised float32 (N, C)).
      point_feature: the dataset's `tfds` point_cloud feature (decodes the bytes).
      point_config: ConfigDict with num_points, point_dim, sampling, crop_low, crop_high.
      seed: int64 (3,), this sample's seed (sampling is deterministic given it).
    Returns:
      frame with point_cloud float32 (P, point_dim), point_mask bool (P,) (False
      on padding repeats) and point_cloud_valid bool () True.
    """
    frame = dict(frame)
    logging.getLogger("absl").addFilter(_QUIET_TFDS_DTYPE_DEPRECATION)  # adds it once
    points = point_feature.decode_example(frame["point_cloud"])
    num_points, point_dim = int(point_config.num_points), int(point_config.point_dim)
    low = np.asarray(point_config.crop_low, np.float32)
    high = np.asarray(point_config.crop_high, np.float32)
    method = str(point_config.sampling)

    def numpy_preprocess(points, seed, file_path, step):
        name = f"{file_path.decode('utf-8', 'replace')} step {int(step)}"
        return preprocess_point_cloud(points, low, high, num_points, point_dim, method, seed.tolist(), name)

    sampled, mask = tf.numpy_function(
        numpy_preprocess, [points, seed, frame["file_path"], frame["step_index"]], [tf.float32, tf.bool],
        stateful=False,
    )
    frame["point_cloud"] = tf.ensure_shape(sampled, (num_points, point_dim))
    frame["point_mask"] = tf.ensure_shape(mask, (num_points,))
    frame["point_cloud_valid"] = tf.constant(True)
    return frame


def add_empty_point_cloud(frame: dict, point_config) -> dict:
    """For 2D-only data: an all-zero (P, point_dim) float32 cloud, all-False point_mask, point_cloud_valid False."""
    frame = dict(frame)
    frame["point_cloud"] = tf.zeros((int(point_config.num_points), int(point_config.point_dim)), tf.float32)
    frame["point_mask"] = tf.zeros((int(point_config.num_points),), tf.bool)
    frame["point_cloud_valid"] = tf.constant(False)
    return frame
