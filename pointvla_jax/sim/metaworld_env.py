"""Meta-World (metaworld 3.1.1) behind the episode loop of `rollout`: a Sawyer task whose observations are what a
real arm with a depth camera has, rendered only when asked for.

    env = MetaWorldEnv(SimConfig(suite="metaworld", task="pick-place", cameras=("corner2",),
                                 point_cloud_cameras=("corner2",), crop_low=..., crop_high=...))
    observation = env.reset(seed=0)          # an Observation: images, the depth camera's cloud, the 9-D state
    reward = env.step(action)                # action (4,): 1.0 once the task's success signal is on
    observation = env.observe()

An episode's seed fixes its configuration (object and goal positions): configuration `seed % 50` of
`metaworld.MT1(task, seed=seed // 50)` (`metaworld_tasks.CONFIGURATIONS_PER_BLOCK`), set with `set_task`;
Meta-World's own `reset(seed=)` ignores its seed. The state is DP3's agent state: the hand and the two finger
sites (`metaworld_tasks.STATE_NAMES`), never the 39-D observation's object poses and goal, which only the
scripted expert reads (`expert_action`, for demonstrations). The cloud goes through
`core.depth_pipeline.DepthPipeline` from a metric depth render, the camera's pinhole intrinsics and its pose
(OpenGL axes), cropped in the world frame; the arm is not self-filtered (`SimConfig._check_metaworld`).

Rendering: MSAA, shadows and reflections off (a 128x128 frame costs ~10 ms on this machine's software GL against
~235 ms with them); corner2 is moved to DP3's pose (`metaworld_tasks.DP3_CAMERA_POSITIONS`), and a camera whose
image would be upside down (its up axis pointing below the horizon at reset) is turned 180 degrees about its
optical axis, which changes the image's orientation and nothing of the cloud.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import mujoco
import numpy as np

from pointvla_jax.sim import camera as cam
from pointvla_jax.sim import metaworld_tasks
from pointvla_jax.sim.config import SimConfig
from pointvla_jax.sim.observation import Observation, PointCloudObserver

# A step's reward once Meta-World's info["success"] is on: the episode loop's success is the maximal reward.
SUCCESS_REWARD = 1.0
_HALF_TURN_ABOUT_Z = np.array([0.0, 0.0, 0.0, 1.0])  # quaternion (w, x, y, z)


class _Physics(NamedTuple):
    """A raw MjModel and MjData where `camera` reads a physics' `.model` and `.data`."""

    model: mujoco.MjModel
    data: mujoco.MjData


@dataclasses.dataclass(frozen=True)
class MetaWorldTask:
    """The episode loop's view of a task: its name, instruction and maximal reward (success)."""

    name: str
    instruction: str
    max_reward: float = SUCCESS_REWARD


def configurations(task: str, block: int) -> list:
    """The 50 `metaworld.Task` configurations of `metaworld.MT1(task + "-v3", seed=block)`."""
    import metaworld

    return list(metaworld.MT1(task + metaworld_tasks.METAWORLD_VERSION_SUFFIX, seed=int(block)).train_tasks)


class MetaWorldEnv(PointCloudObserver):
    """One Meta-World task with on-demand observations (module docstring)."""

    def __init__(self, config: SimConfig):
        if not config.metaworld:
            raise ValueError(f"MetaWorldEnv runs Meta-World's scenes, not {config.suite!r}")
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS

        self.config = config
        self.task = MetaWorldTask(config.task, config.instruction)
        self.platform_height = 0.0  # the episode loop reports it; Meta-World has no platforms
        self._env = ALL_V3_ENVIRONMENTS[config.task + metaworld_tasks.METAWORLD_VERSION_SUFFIX]()
        self._blocks: dict[int, list] = {}  # MT1 seed → its 50 configurations
        self.physics = _Physics(self._env.model, self._env.data)
        self._place_cameras()
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self._expert = None
        self._seed = 0
        self.steps = 0
        self.success = False
        self._observation_39 = None  # Meta-World's own observation: the scripted expert's input only
        self._start_episode_clouds()

    @property
    def instruction(self) -> str:
        return self.task.instruction

    def _place_cameras(self) -> None:
        model, data = self.physics
        for name, position in metaworld_tasks.DP3_CAMERA_POSITIONS.items():
            model.cam_pos[cam.camera_id(self.physics, name)] = position
        mujoco.mj_forward(model, data)
        for index in range(model.ncam):
            if data.cam_xmat[index].reshape(3, 3)[2, 1] < 0:  # the image's up direction points down
                rolled = np.empty(4)
                mujoco.mju_mulQuat(rolled, model.cam_quat[index].copy(), _HALF_TURN_ABOUT_Z)
                model.cam_quat[index] = rolled
        mujoco.mj_forward(model, data)
        model.vis.quality.offsamples = 0  # no MSAA: 20x cheaper in software GL

    def _renderer(self, size) -> mujoco.Renderer:
        key = (int(size[0]), int(size[1]))
        if key not in self._renderers:
            model = self.physics.model
            model.vis.global_.offheight = max(model.vis.global_.offheight, key[0])
            model.vis.global_.offwidth = max(model.vis.global_.offwidth, key[1])
            renderer = mujoco.Renderer(model, *key)
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
            self._renderers[key] = renderer
        return self._renderers[key]

    def render(self, camera: str, size=(128, 128)) -> np.ndarray:
        """(H, W, 3) uint8 image of a scene camera."""
        renderer = self._renderer(size)
        renderer.update_scene(self.physics.data, camera=cam.camera_id(self.physics, camera))
        return renderer.render().copy()

    def render_depth(self, camera: str, size=(128, 128)) -> np.ndarray:
        """(H, W) float32 metric depth along the camera's axis."""
        renderer = self._renderer(size)
        renderer.enable_depth_rendering()
        try:
            renderer.update_scene(self.physics.data, camera=cam.camera_id(self.physics, camera))
            return renderer.render().astype(np.float32)
        finally:
            renderer.disable_depth_rendering()

    def configuration(self, seed: int):
        """The `metaworld.Task` an episode with `seed` is played in (module docstring)."""
        block, index = divmod(int(seed), metaworld_tasks.CONFIGURATIONS_PER_BLOCK)
        if block not in self._blocks:
            self._blocks = {block: configurations(self.config.task, block)}  # one block at a time is enough
        return self._blocks[block][index]

    def reset(self, seed: int, observe: bool = True) -> Observation | None:
        """Starts an episode in the seed's configuration, the hand at Meta-World's start."""
        if not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**31:
            raise ValueError(f"seed must be an int in [0, 2**31), got {seed!r}")
        self._seed = int(seed)
        self._env.set_task(self.configuration(self._seed))
        self._observation_39, _ = self._env.reset()
        self.steps, self.success = 0, False
        self._start_episode_clouds()
        return self.observe() if observe else None

    def step(self, action: np.ndarray) -> float:
        """Applies one (4,) action (hand displacement, gripper) for one control step (12.5 ms); returns
        SUCCESS_REWARD at the steps where the task's success signal is on, else 0."""
        action = np.asarray(action, np.float64)
        if action.shape != (metaworld_tasks.ACTION_DIM,):
            raise ValueError(f"action must have shape ({metaworld_tasks.ACTION_DIM},), got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action at step {self.steps} has NaN or inf: {action}")
        if self.steps >= min(self.config.max_steps, metaworld_tasks.MAX_PATH_LENGTH):
            raise ValueError(f"{self.config.task} seed {self._seed}: step {self.steps + 1} is past the episode's "
                             f"{self.config.max_steps} steps (Meta-World raises past "
                             f"{metaworld_tasks.MAX_PATH_LENGTH}); reset first")
        self._observation_39, _, _, _, info = self._env.step(action)
        self.steps += 1
        success = bool(info["success"])
        self.success = self.success or success
        return SUCCESS_REWARD if success else 0.0

    def robot_state(self) -> np.ndarray:
        """(9,) float32: the hand's position and the right and left finger sites', world frame, metres."""
        data = self.physics.data
        return np.concatenate([data.body("hand").xpos, data.site("rightEndEffector").xpos,
                               data.site("leftEndEffector").xpos]).astype(np.float32)

    state = robot_state

    def expert_action(self) -> np.ndarray:
        """(4,) float32 action of Meta-World's scripted expert now (it reads the privileged 39-D observation:
        demonstrations only), clipped to the action box [-1, 1] as Meta-World executes it (the experts' own
        output reaches 8 where they saturate)."""
        if self._expert is None:
            from metaworld.policies import ENV_POLICY_MAP

            self._expert = ENV_POLICY_MAP[self.config.task + metaworld_tasks.METAWORLD_VERSION_SUFFIX]()
        return np.clip(self._expert.get_action(self._observation_39), -1.0, 1.0).astype(np.float32)

    def _depth_cameras(self) -> tuple:
        size = self.config.depth_size or self.config.image_size
        return tuple(cam.depth_camera(self.physics, c, size) for c in self.config.point_cloud_cameras)

    def observe(self) -> Observation:
        """Renders the configured cameras and the point cloud at the current state."""
        config = self.config
        images = {c: self.render(c, config.image_size) for c in config.cameras}
        point_cloud = point_mask = None
        if config.has_point_cloud:
            depth_size = config.depth_size or config.image_size
            depths = {c: self.render_depth(c, depth_size) for c in config.point_cloud_cameras}
            colours = None
            if config.point_dim == 6:
                colours = {c: images[c] if depth_size == config.image_size else self.render(c, depth_size)
                           for c in config.point_cloud_cameras}
            point_cloud, point_mask = self._point_cloud(depths, colours)
        return Observation(images=images, point_cloud=point_cloud, point_mask=point_mask, state=self.robot_state(),
                           instruction=self.instruction, step=self.steps)

    def close(self) -> None:
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()
        self._env.close()
