"""The RLDS feature schema of a PointVLA dataset (design §5), and its description.

One episode = one TFDS example:

  steps: Dataset of
    observation/image_<cam>: uint8 (H, W, 3), one per camera, PNG (lossless) or JPEG
    observation/point_cloud: float32 (N, point_dim), N free per step (absent in 2D-only data)
    observation/state:       float32 (state_dim,) the robot state; in sim demos made with
                             `make_demos --object-state` followed by each object's xyz + quaternion
                             (`pointvla_jax.sim.tasks.state_names`, named in demos_summary.json)
    action:                  float32 (action_dim,)
    language_instruction:    string
    reasoning:               string ("" where there is none)
    is_first, is_last, is_terminal: bool
  episode_metadata/file_path: string

The point cloud is stored as serialised bytes: TFDS cannot stack a ragged
(N, C) tensor inside a nested `Dataset`, and its bytes encoding keeps N free.
"""

from __future__ import annotations

import dataclasses

import numpy as np

IMAGE_PREFIX = "image_"
IMAGE_ENCODINGS = ("png", "jpeg")
DEFAULT_VERSION = "1.0.0"


@dataclasses.dataclass(frozen=True)
class DatasetSpec:
    """What a dataset holds; it fixes the feature schema.

    Attributes:
      name: dataset name, the folder under the output directory.
      cameras: camera names; each becomes `observation/image_<name>`.
      image_size: (H, W) of every camera image.
      state_dim: length of `observation/state`.
      action_dim: length of `action`.
      point_dim: 3 (xyz), 6 (xyz + rgb) or 0 (no point cloud: a 2D-only dataset).
      image_encoding: "png" (lossless, the default) or "jpeg" (smaller, lossy).
      version: TFDS version string, the folder under the name.
    """

    name: str
    cameras: tuple[str, ...]
    image_size: tuple[int, int]
    state_dim: int = 14
    action_dim: int = 14
    point_dim: int = 3
    image_encoding: str = "png"
    version: str = DEFAULT_VERSION

    def __post_init__(self):
        if not self.name or "/" in self.name:
            raise ValueError(f"DatasetSpec.name: expected a plain folder name, got {self.name!r}")
        if not self.cameras:
            raise ValueError("DatasetSpec.cameras: at least one camera is needed")
        if len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"DatasetSpec.cameras: duplicate names in {self.cameras}")
        if len(self.image_size) != 2 or min(self.image_size) < 1:
            raise ValueError(f"DatasetSpec.image_size: expected (H, W), got {self.image_size}")
        if self.point_dim not in (0, 3, 6):
            raise ValueError(f"DatasetSpec.point_dim: expected 0, 3 or 6, got {self.point_dim}")
        if self.image_encoding not in IMAGE_ENCODINGS:
            raise ValueError(
                f"DatasetSpec.image_encoding: expected one of {IMAGE_ENCODINGS}, got {self.image_encoding!r}"
            )
        object.__setattr__(self, "cameras", tuple(self.cameras))
        object.__setattr__(self, "image_size", tuple(int(s) for s in self.image_size))

    @property
    def has_point_cloud(self) -> bool:
        return self.point_dim > 0


def make_features(spec: DatasetSpec):
    """The `tfds.features.FeaturesDict` of an episode for `spec`."""
    import tensorflow_datasets as tfds  # slow import: only where TFDS is needed

    features = tfds.features
    height, width = spec.image_size
    observation = {
        f"{IMAGE_PREFIX}{cam}": features.Image(
            shape=(height, width, 3), dtype=np.uint8, encoding_format=spec.image_encoding
        )
        for cam in spec.cameras
    }
    observation["state"] = features.Tensor(shape=(spec.state_dim,), dtype=np.float32)
    if spec.has_point_cloud:
        observation["point_cloud"] = features.Tensor(
            shape=(None, spec.point_dim), dtype=np.float32, encoding="bytes"
        )
    step = {
        "observation": features.FeaturesDict(observation),
        "action": features.Tensor(shape=(spec.action_dim,), dtype=np.float32),
        "language_instruction": features.Text(),
        "reasoning": features.Text(),
        "is_first": features.Scalar(dtype=np.bool_),
        "is_last": features.Scalar(dtype=np.bool_),
        "is_terminal": features.Scalar(dtype=np.bool_),
    }
    return features.FeaturesDict(
        {
            "steps": features.Dataset(step),
            "episode_metadata": features.FeaturesDict({"file_path": features.Text()}),
        }
    )


def spec_from_info(info) -> DatasetSpec:
    """Reads the `DatasetSpec` back from a loaded dataset's `tfds.core.DatasetInfo`."""
    observation = info.features["steps"]["observation"]
    keys = list(observation.keys())
    cameras = tuple(sorted(k[len(IMAGE_PREFIX):] for k in keys if k.startswith(IMAGE_PREFIX)))
    if not cameras or "state" not in keys:
        raise ValueError(f"dataset {info.name}: not a PointVLA RLDS dataset (observation keys {keys}); a dataset "
                         "of another RLDS schema is read for training through its entry's key_map (docs/data.md)")
    first_image = observation[f"{IMAGE_PREFIX}{cameras[0]}"]
    point_dim = observation["point_cloud"].shape[-1] if "point_cloud" in keys else 0
    return DatasetSpec(
        name=info.name,
        cameras=cameras,
        image_size=tuple(first_image.shape[:2]),
        state_dim=observation["state"].shape[0],
        action_dim=info.features["steps"]["action"].shape[0],
        point_dim=point_dim,
        image_encoding=first_image.encoding_format or "png",
        version=str(info.version),
    )
