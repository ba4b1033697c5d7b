"""The simulation wrapper: a gym-aloha task (joint space, 50 Hz) whose observations carry camera
images, a workspace point cloud and the robot state, rendered only when asked for.

    env = AlohaSimEnv(SimConfig(task="transfer_cube"))
    observation = env.reset(seed=0)          # an Observation
    reward = env.step(action)                # action (14,): physics only, no rendering
    observation = env.observe()              # renders the cameras and the point cloud now

`SimConfig` lives in `config` (no MuJoCo import there). The robot state is gym-aloha's
(ACT's) qpos: per arm 6 joint angles (rad) and the gripper opening normalised to [0, 1]
(0 closed); actions have the same layout (joint targets). With `SimConfig.object_state` the
state continues with the task objects' poses read from the physics now (`tasks.state_names`),
the same function for recorded demonstrations and for closed loop.
"""

from __future__ import annotations

import numpy as np
from dm_control.rl import control
from dm_control.suite import base
from gym_aloha.constants import DT, START_ARM_POSE
from gym_aloha.tasks.sim import BimanualViperXTask
from gym_aloha.tasks.sim_end_effector import BimanualViperXEndEffectorTask

from pointvla_jax.sim import camera as cam
from pointvla_jax.sim import scenes
from pointvla_jax.sim.config import SimConfig
from pointvla_jax.sim.observation import Observation, PointCloudObserver
from pointvla_jax.sim.tasks import ACTION_DIM, REWARDS, TaskSpec, contact_pairs, get_task, sample_object_poses


class _ArrangedTask:
    """Places the episode's objects (and platforms) with `arrange(physics)` at reset.

    gym-aloha's own tasks read the object pose from a module-level global and render three
    640x480 cameras in every `get_observation` (~0.2 s a step here); these take the poses
    as data and leave rendering to the caller, who renders only when a policy needs it.
    """

    def __init__(self, task: TaskSpec, arrange, supports: tuple[str, ...], random=None):
        super().__init__(random=random)
        self.spec = task
        self.max_reward = task.max_reward
        self._arrange = arrange
        self._supports = supports
        self._reward = REWARDS[task.name]

    def get_reward(self, physics) -> int:
        return self._reward(contact_pairs(physics), self._supports)

    def get_observation(self, physics) -> dict:
        # Cheap state only: images and point clouds are rendered by the caller on demand.
        return {"qpos": self.get_qpos(physics), "qvel": self.get_qvel(physics),
                "env_state": physics.data.qpos[16:].copy()}


class JointSpaceTask(_ArrangedTask, BimanualViperXTask):
    """The joint-space task: action (14,) = per arm 6 joint targets + normalised gripper (0 closed, 1 open)."""

    def initialize_episode(self, physics):
        with physics.reset_context():
            physics.named.data.qpos[:16] = START_ARM_POSE
            np.copyto(physics.data.ctrl, START_ARM_POSE)
            self._arrange(physics)
        base.Task.initialize_episode(self, physics)


class EndEffectorTask(_ArrangedTask, BimanualViperXEndEffectorTask):
    """The mocap twin: action (16,) = per arm xyz, quaternion (w, x, y, z), normalised gripper."""

    def initialize_episode(self, physics):
        with physics.reset_context():
            self.initialize_robots(physics)
            self._arrange(physics)
        base.Task.initialize_episode(self, physics)

    def get_observation(self, physics) -> dict:
        observation = super().get_observation(physics)
        observation["mocap_pose_left"] = np.concatenate([physics.data.mocap_pos[0], physics.data.mocap_quat[0]])
        observation["mocap_pose_right"] = np.concatenate([physics.data.mocap_pos[1], physics.data.mocap_quat[1]])
        return observation


def make_environment(config: SimConfig, layout_fn, end_effector: bool = False) -> control.Environment:
    """A dm_control Environment of the task's scene (joint space, or its mocap twin) with the variant.

    `layout_fn()` returns the next episode's (object poses (K, 7) with the variant applied, platform
    height in metres).
    """
    task = get_task(config.task)
    physics = scenes.build_physics(task, config.variant, end_effector, config.shadow_size, config.offsamples)
    arrange = lambda p: scenes.arrange(p, task, config.variant, *layout_fn())  # noqa: E731
    supports = scenes.support_geoms(task, config.variant)
    task_cls = EndEffectorTask if end_effector else JointSpaceTask
    # The time limit is the caller's (episode_len), as gym-aloha does with its step counter.
    return control.Environment(physics, task_cls(task, arrange, supports), time_limit=float("inf"),
                               control_timestep=DT, n_sub_steps=None, flat_observation=False)


class AlohaSimEnv(PointCloudObserver):
    """A joint-space gym-aloha task with on-demand observations (see the module docstring)."""

    def __init__(self, config: SimConfig):
        if config.suite != "aloha":
            raise ValueError(f"AlohaSimEnv runs gym-aloha's scenes, not {config.suite!r} (sim.make_env picks the "
                             f"environment of a config's suite)")
        self.config = config
        self.task = get_task(config.task)
        self._poses = None
        self.platform_height = 0.0  # the current episode's (metres; `Variant.platform_height_for`)
        self._env = make_environment(config, lambda: (self._poses, self.platform_height))
        self._object_slices = scenes.object_qpos_slices(self.physics, self.task)
        self._excluded_geoms = scenes.robot_geoms(self.physics) if config.robot_filter == "segmentation" else ()
        self._self_filter = (scenes.aloha_self_filter_spec(self.task, config.self_filter_margin)
                             if config.robot_filter == "kinematic" else None)
        self._seed = 0
        self.steps = 0
        self.last_state = None
        self._start_episode_clouds()

    @property
    def physics(self):
        return self._env.physics

    @property
    def instruction(self) -> str:
        return self.task.instruction

    def object_poses(self, seed: int) -> np.ndarray:
        """The (K, 7) float64 object poses an episode with `seed` starts from (variant applied)."""
        variant = self.config.variant
        return scenes.initial_poses(self.task, variant, sample_object_poses(self.task, seed),
                                    variant.platform_height_for(seed))

    def reset(self, seed: int, observe: bool = True, platform_height: float | None = None) -> Observation | None:
        """Starts an episode: gym-aloha's object poses for `seed`, the arms at their start pose, and
        the platforms (height variants) at the seed's height (`platform_height`).

        Args:
          platform_height: metres, instead of the seed's (e.g. one scene at several heights); only in
            the height_range variant, whose platforms are resized at reset.
        """
        if not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**32:
            raise ValueError(f"seed must be an int in [0, 2**32), got {seed!r}")
        variant = self.config.variant
        if platform_height is not None and variant.kind != "height_range":
            raise ValueError(f"reset(platform_height=...) needs the height_range variant, not {variant.name!r}")
        self._seed = int(seed)
        self.platform_height = variant.platform_height_for(self._seed) if platform_height is None \
            else float(platform_height)
        sampled = sample_object_poses(self.task, self._seed)
        self._poses = scenes.initial_poses(self.task, variant, sampled, self.platform_height)
        timestep = self._env.reset()
        self.steps = 0
        self._start_episode_clouds()
        self.last_state = timestep.observation["qpos"].astype(np.float32)
        return self.observe() if observe else None

    def step(self, action: np.ndarray) -> float:
        """Applies one (14,) joint-space action for one control step (DT = 0.02 s); returns the reward (0..4)."""
        action = np.asarray(action, np.float64)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"action must have shape ({ACTION_DIM},), got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action at step {self.steps} has NaN or inf: {action}")
        timestep = self._env.step(action)
        self.steps += 1
        self.last_state = timestep.observation["qpos"].astype(np.float32)
        return float(timestep.reward)

    def robot_state(self) -> np.ndarray:
        """(14,) float32 robot state now."""
        return self.last_state.copy()

    def object_poses_now(self) -> np.ndarray:
        """(K, 7) float64 poses of the task's objects now (free-joint qpos: xyz, quaternion w, x, y, z)."""
        qpos = self.physics.data.qpos
        return np.stack([qpos[where] for where in self._object_slices])

    def state(self) -> np.ndarray:
        """(config.state_dim,) float32 state a policy sees now: the robot's, then the object poses when
        `config.object_state` (rounded to float32 once, as demonstrations store them)."""
        if not self.config.object_state:
            return self.robot_state()
        return np.concatenate([self.last_state, self.object_poses_now().reshape(-1).astype(np.float32)])

    def close(self) -> None:
        """Nothing to free now: dm_control frees the physics and its render contexts with it."""

    def render(self, camera: str, size=(240, 320)) -> np.ndarray:
        """(H, W, 3) uint8 image of any scene camera (for videos)."""
        return cam.render_rgb(self.physics, camera, size)

    def _depth_cameras(self) -> tuple:
        size = self.config.depth_size or self.config.image_size
        return tuple(cam.depth_camera(self.physics, c, size) for c in self.config.point_cloud_cameras)

    def _self_filter_state(self):
        # The arms' measured joints: ACT's 14-D qpos, as a real ALOHA's encoders give it.
        return self.robot_state()

    def observe(self) -> Observation:
        """Renders the configured cameras and the point cloud at the current state."""
        config = self.config
        images = {c: cam.render_rgb(self.physics, c, config.image_size) for c in config.cameras}
        point_cloud = point_mask = None
        if config.has_point_cloud:
            depth_size = config.depth_size or config.image_size
            depths = {}
            for c in config.point_cloud_cameras:
                depths[c] = cam.render_depth(self.physics, c, depth_size)
                if len(self._excluded_geoms):
                    depths[c] = cam.without_geoms(self.physics, c, depth_size, depths[c], self._excluded_geoms)
            colours = None
            if config.point_dim == 6:  # registered RGB: reuse the observation's images when sizes match
                colours = {c: images[c] if depth_size == config.image_size
                           else cam.render_rgb(self.physics, c, depth_size) for c in config.point_cloud_cameras}
            point_cloud, point_mask = self._point_cloud(depths, colours)
        return Observation(images=images, point_cloud=point_cloud, point_mask=point_mask, state=self.state(),
                           instruction=self.instruction, step=self.steps)
