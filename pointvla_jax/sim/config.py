"""Configuration of the simulation, importable without MuJoCo, dm_control or a renderer.

(TensorFlow and MuJoCo's EGL rendering crash when they share a process; code that writes
TFDS datasets imports only this module of the simulation.)
"""

from __future__ import annotations

import dataclasses

import numpy as np

from pointvla_jax.core.points import SAMPLING_METHODS
from pointvla_jax.sim.tasks import get_task, state_names

VARIANT_KINDS = ("standard", "height", "photo")


@dataclasses.dataclass(frozen=True)
class Variant:
    """A scene variant: "standard", "height" (objects on a platform) or "photo" (flat visual-only
    plates); `pointvla_jax.sim.scenes` describes how each is built. Lengths in metres."""

    kind: str = "standard"
    platform_height: float = 0.0
    platform_margin: float = 0.0
    photo_thickness: float = 0.001

    def __post_init__(self):
        if self.kind not in VARIANT_KINDS:
            raise ValueError(f"unknown scene variant {self.kind!r}; expected one of {VARIANT_KINDS}")
        if self.kind == "height" and not self.platform_height > 0:
            raise ValueError(f"the height variant needs platform_height > 0 (metres), got {self.platform_height}")
        if self.kind != "height" and self.platform_height:
            raise ValueError(f"platform_height={self.platform_height} is only used by the height variant, "
                             f"not {self.kind!r}")
        if self.platform_margin < 0 or not 0 < self.photo_thickness < 0.01:
            raise ValueError(f"bad variant sizes: platform_margin {self.platform_margin} (>= 0), "
                             f"photo_thickness {self.photo_thickness} (in (0, 0.01) m)")

    @property
    def name(self) -> str:
        return f"height_{self.platform_height * 1000:g}mm" if self.kind == "height" else self.kind


SCENE_CAMERAS = ("top", "angle", "left_pillar", "right_pillar", "front_close", "left_wrist", "right_wrist")
# Table area in front of the robots, world frame (metres): x across, y away from the robots'
# bases, z up. The lower z keeps the table plane out of the cloud (it is at z = 0 and would
# take most of the points); the platform of the height variant stays in it.
DEFAULT_CROP_LOW = (-0.45, 0.15, 0.002)
DEFAULT_CROP_HIGH = (0.45, 1.05, 0.60)


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Configuration of a simulated task and its observations.

    Attributes:
      task: "transfer_cube" or "insertion".
      cameras: cameras whose RGB images an observation carries (any of SCENE_CAMERAS).
      image_size: (H, W) of those images.
      point_cloud_cameras: cameras whose depth is back-projected and merged; () for no point cloud.
      depth_size: (H, W) of the depth renders; None: image_size.
      num_points: points per observation after the crop (sampled, see `sampling`).
      point_dim: 3 (xyz) or 6 (xyz + rgb in [0, 1]; the rgb cameras must be among `cameras`).
      sampling: "uniform" or "farthest".
      crop_low, crop_high: the workspace box, world frame, metres.
      variant: the scene variant (`Variant`).
      episode_len: steps of an episode; None: the task's (400).
      shadow_size, offsamples: MuJoCo render quality (see `scenes.build_physics`).
      object_state: append the task objects' poses to the robot state (`tasks.state_names`: per object
        xyz then quaternion w, x, y, z, world frame), in demonstrations and in closed loop alike: the
        state-only reference policy reads them instead of images.
    """

    task: str = "transfer_cube"
    cameras: tuple[str, ...] = ("top", "left_wrist", "right_wrist")
    image_size: tuple[int, int] = (120, 160)
    point_cloud_cameras: tuple[str, ...] = ("top",)
    depth_size: tuple[int, int] | None = None
    num_points: int = 1024
    point_dim: int = 3
    sampling: str = "uniform"
    crop_low: tuple[float, float, float] = DEFAULT_CROP_LOW
    crop_high: tuple[float, float, float] = DEFAULT_CROP_HIGH
    variant: Variant = Variant()
    episode_len: int | None = None
    shadow_size: int = 0
    offsamples: int = 0
    object_state: bool = False

    def __post_init__(self):
        get_task(self.task)
        for field in ("cameras", "point_cloud_cameras"):
            names = tuple(getattr(self, field))
            object.__setattr__(self, field, names)
            unknown = [c for c in names if c not in SCENE_CAMERAS]
            if unknown:
                raise ValueError(f"SimConfig.{field}: unknown cameras {unknown}; expected some of {SCENE_CAMERAS}")
            if len(set(names)) != len(names):
                raise ValueError(f"SimConfig.{field}: duplicate cameras in {names}")
        for field in ("image_size", "depth_size"):
            size = getattr(self, field)
            if size is None:
                continue
            if len(size) != 2 or min(size) < 1:
                raise ValueError(f"SimConfig.{field}: expected (H, W) with positive sizes, got {size}")
            object.__setattr__(self, field, tuple(int(s) for s in size))
        if self.point_cloud_cameras:
            if self.num_points < 1:
                raise ValueError(f"SimConfig.num_points must be positive, got {self.num_points}")
            if self.point_dim not in (3, 6):
                raise ValueError(f"SimConfig.point_dim: expected 3 or 6, got {self.point_dim}")
            if self.point_dim == 6 and not set(self.point_cloud_cameras) <= set(self.cameras):
                raise ValueError("SimConfig: rgb point clouds (point_dim 6) need their cameras among `cameras`")
            if self.sampling not in SAMPLING_METHODS:
                raise ValueError(f"SimConfig.sampling: expected one of {SAMPLING_METHODS}, got {self.sampling!r}")
            low, high = np.asarray(self.crop_low, float), np.asarray(self.crop_high, float)
            if low.shape != (3,) or high.shape != (3,) or np.any(low >= high):
                raise ValueError(f"SimConfig: crop box needs 3 coordinates with low < high, got {low} and {high}")
        if not isinstance(self.variant, Variant):
            raise ValueError(f"SimConfig.variant must be a Variant, got {type(self.variant).__name__}")
        if self.episode_len is not None and self.episode_len < 1:
            raise ValueError(f"SimConfig.episode_len must be positive, got {self.episode_len}")

    @property
    def max_steps(self) -> int:
        return self.episode_len or get_task(self.task).episode_len

    @property
    def has_point_cloud(self) -> bool:
        return bool(self.point_cloud_cameras)

    @property
    def state_dim(self) -> int:
        """Length of an observation's state: 14 (robot), + 7 per task object with `object_state`."""
        return len(state_names(get_task(self.task), self.object_state))
