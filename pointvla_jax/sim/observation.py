"""What a policy sees at one step, and the point cloud both simulators make of their depth renders.

Both environments (`env.AlohaSimEnv`, `metaworld_env.MetaWorldEnv`) make their cloud here, through the same
`core.depth_pipeline.DepthPipeline` a real robot's frames go through, with the same handling of an empty crop.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from pointvla_jax.core.depth_pipeline import DepthPipeline
from pointvla_jax.core.points import EmptyPointCloudError, no_points


@dataclasses.dataclass(frozen=True)
class Observation:
    """What a policy sees at one step.

    Attributes:
      images: {camera: (H, W, 3) uint8}.
      point_cloud: (num_points, point_dim) float32 world-frame points, or None (no point cloud cameras).
      point_mask: (num_points,) bool, False on the repeats that pad a crop with fewer points
        (the model's `points_mask`), or None.
      state: (state_dim,) float32: the robot state (ALOHA: qpos as ACT, 14, then with `SimConfig.object_state`
        the objects' poses, 7 each; Meta-World: the hand and finger sites, 9; `SimConfig.state_names`).
      instruction: the task's language instruction.
      step: the control step this observation was taken at (0 after reset).
    """

    images: dict[str, np.ndarray]
    point_cloud: np.ndarray | None
    point_mask: np.ndarray | None
    state: np.ndarray
    instruction: str
    step: int


class PointCloudObserver:
    """The cloud of an environment's depth cameras (a mixin): the subclass sets `config` (a `SimConfig`),
    `steps`, `_seed`, calls `_start_episode_clouds()` at every reset and gives `_depth_cameras()` and
    `_self_filter_state()`."""

    _self_filter = None  # a core.self_filter.SelfFilterSpec, or None
    _depth_pipeline = None  # kept while the depth cameras stay where they are

    def _start_episode_clouds(self) -> None:
        self._last_point_cloud = None  # (points, mask) of the episode's last non-empty cloud
        self.held_point_cloud_steps = 0  # this episode's observations that saw it (`hold_last_point_cloud`)
        self.empty_point_cloud_steps = 0  # this episode's observations read as holding no points

    def _depth_cameras(self) -> tuple:
        """The `core.cameras.DepthCamera` of every point-cloud camera at its current pose."""
        raise NotImplementedError

    def _self_filter_state(self):
        """The joint state the self-filter poses the robot by (None without one)."""
        return None

    def depth_pipeline(self) -> DepthPipeline:
        """The `core.depth_pipeline.DepthPipeline` of the point-cloud cameras at their current poses: what a
        real robot with these cameras, this crop and its self-filter would run."""
        config = self.config
        cameras = self._depth_cameras()
        if self._depth_pipeline is None or self._depth_pipeline.cameras != cameras:
            self._depth_pipeline = DepthPipeline(
                cameras=cameras, crop_low=config.crop_low, crop_high=config.crop_high, num_points=config.num_points,
                point_dim=config.point_dim, sampling=config.sampling, self_filter=self._self_filter)
        return self._depth_pipeline

    def _point_cloud(self, depths, colours) -> tuple[np.ndarray, np.ndarray]:
        """The cropped, self-filtered and sampled (num_points, point_dim) float32 cloud and its (num_points,)
        bool mask, from the depth renders {camera: (H, W) float32} (and {camera: (H, W, 3) uint8} colours)."""
        config = self.config
        try:
            # The sampling seed is (episode seed, step): rollouts are reproducible without hidden RNG state.
            cloud = self.depth_pipeline()(depths, joint_state=self._self_filter_state(), rgb=colours,
                                          seed=(self._seed, self.steps),
                                          where=f"{config.task} seed {self._seed} step {self.steps}")
        except EmptyPointCloudError as error:
            if config.hold_last_point_cloud and self._last_point_cloud is not None:
                self.held_point_cloud_steps += 1
                return tuple(array.copy() for array in self._last_point_cloud)
            if config.empty_point_cloud == "no_points":
                self.empty_point_cloud_steps += 1
                return no_points(config.num_points, config.point_dim)
            if config.hold_last_point_cloud:
                raise EmptyPointCloudError(f"{error} (hold_last_point_cloud: no earlier cloud in this episode "
                                           "to hold)") from error
            raise
        self._last_point_cloud = cloud
        return cloud
