"""Recording scripted demonstrations as episodes for the RLDS writer (`pointvla_jax.data.writer`).

`demo_recorder(config)` gives the recorder of the config's suite: `DemoRecorder` (gym-aloha) or
`MetaWorldDemoRecorder` (Meta-World's own scripted experts, which act on its privileged 39-D observation; the
episodes record only what the policy may see).

gym-aloha, per seed: plan in the mocap scene (`scripted`), replay the joint trajectory in the joint-space
scene without rendering to check it succeeds, and only then replay it again rendering an
observation at every step (physics is deterministic, so the two replays agree; the recorded
one is checked too). Failed demonstrations are counted and skipped, never written; so is one whose recorded
replay meets a step with an empty point cloud (`DemoAttempt.unrecordable` says so).

An episode's `file_path` (its RLDS `episode_metadata`) names its task, variant, seed and, in the
height_range variant, its platform height (`config.demo_file_path`, read back by
`config.parse_demo_file_path`).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from pointvla_jax.core.points import PointCloudError
from pointvla_jax.sim.config import SimConfig, demo_file_path
from pointvla_jax.sim.env import AlohaSimEnv
from pointvla_jax.sim.photo import PhotoMonitor
from pointvla_jax.sim.scripted import ScriptedDemonstrator


@dataclasses.dataclass(frozen=True)
class DemoAttempt:
    """How one scripted attempt went: the seed, its platform height (metres, 0 without platforms),
    whether it succeeded, its stage, the seconds spent, why a successful plan was not recorded
    (`unrecordable`, "" otherwise), and how many recorded steps hold an earlier cloud
    (`held_point_cloud_steps`, `SimConfig.hold_last_point_cloud`)."""

    seed: int
    platform_height: float
    success: bool
    stages_completed: int
    plan_seconds: float
    record_seconds: float
    unrecordable: str = ""
    held_point_cloud_steps: int = 0


class DemoRecorder:
    """Makes episodes of one task (and scene variant) from seeds.

    `assumed_platform_height` makes the scripted policy height-blind (`ScriptedDemonstrator`); only
    for checks (`check`): such demonstrations are not recorded.
    """

    def __init__(self, config: SimConfig, assumed_platform_height: float | None = None):
        self.config = config
        self.env = AlohaSimEnv(config)
        self.demonstrator = ScriptedDemonstrator(config, assumed_platform_height)

    def close(self) -> None:
        """Nothing to free: dm_control frees its physics and render contexts itself."""

    def _replay(self, actions: np.ndarray, seed: int, record: bool):
        """Returns the observations (if recorded), the highest reward stage, and the photo
        criterion's verdict (None outside the photo variant)."""
        observations, best = [], 0.0
        observation = self.env.reset(seed, observe=record)
        monitor = PhotoMonitor(self.env.physics, self.env.task) if self.config.variant.kind == "photo" else None
        for action in actions:
            if record:
                observations.append(observation)
            best = max(best, self.env.step(action))
            if monitor is not None:
                monitor.update(self.env.physics, self.env.robot_state())
            if record:
                observation = self.env.observe() if len(observations) < len(actions) else None
        return observations, int(best), None if monitor is None else monitor.success

    def check(self, seed: int) -> tuple[np.ndarray, DemoAttempt]:
        """Plans and replays the scripted demonstration of `seed` without rendering.

        Success is the task's (stage 4); in the photo variant, the photo criterion's (so a
        scripted policy, which grasps at the photo, fails).

        Returns:
          (joint_actions (T, 14) float32, attempt).
        """
        start = time.perf_counter()
        plan = self.demonstrator.plan(seed)
        _, stages, photo_success = self._replay(plan.joint_actions, seed, record=False)
        success = stages >= self.env.task.max_reward if photo_success is None else photo_success
        if self.env.platform_height != plan.platform_height:  # both draw it from the seed
            raise RuntimeError(f"seed {seed}: the replay's platform height {self.env.platform_height} is not the "
                               f"plan's {plan.platform_height}")
        attempt = DemoAttempt(seed=seed, platform_height=plan.platform_height, success=success,
                              stages_completed=stages, plan_seconds=time.perf_counter() - start, record_seconds=0.0)
        return plan.joint_actions, attempt

    def record(self, seed: int) -> tuple[dict | None, DemoAttempt]:
        """One scripted demonstration from `seed`, recorded only if `check` finds it succeeds.

        Returns:
          (episode, attempt): episode is None when the demonstration failed, else the writer's
          dict: images {camera: uint8 (T, H, W, 3)}, state float32 (T, config.state_dim: 14, + the object
          poses with `object_state`), action float32 (T, 14), point_cloud: T float32 (N_t, C) (absent
          without point cloud cameras), language_instruction str, file_path (`config.demo_file_path`).
        """
        if self.demonstrator.assumed_platform_height is not None:
            raise ValueError("a height-blind scripted policy (assumed_platform_height) is for checks only: its "
                             "demonstrations are not recorded")
        actions, attempt = self.check(seed)
        if not attempt.success:
            return None, attempt
        start = time.perf_counter()
        try:
            observations, stages, _ = self._replay(actions, seed, record=True)
        except PointCloudError as error:
            # A step whose cloud holds no point (with the arms' points removed, the arms can hide the object and
            # its support from the camera) cannot be a training sample: the pipeline and the model need one.
            return None, dataclasses.replace(attempt, success=False, unrecordable=str(error),
                                             record_seconds=time.perf_counter() - start)
        success = stages >= self.env.task.max_reward
        episode = episode_dict(self.config, observations, actions, self.env.instruction, seed,
                               attempt.platform_height) if success else None
        return episode, dataclasses.replace(attempt, success=success, stages_completed=stages,
                                            record_seconds=time.perf_counter() - start,
                                            held_point_cloud_steps=self.env.held_point_cloud_steps)


class MetaWorldDemoRecorder:
    """Meta-World's scripted expert of one task, from seeds (configurations, `metaworld_env`): an episode runs
    until the first step with the task's success signal (Meta-World's `info["success"]`, the evaluation's
    criterion) or `config.max_steps`, and is kept only if it succeeded."""

    def __init__(self, config: SimConfig):
        from pointvla_jax.sim.metaworld_env import MetaWorldEnv

        self.config = config
        self.env = MetaWorldEnv(config)

    def close(self) -> None:
        """Frees the renderers (their GL contexts) now, not at the interpreter's exit."""
        self.env.close()

    def _run(self, seed: int, record: bool):
        observations, actions = [], []
        observation = self.env.reset(seed, observe=record)
        for _ in range(self.config.max_steps):
            action = self.env.expert_action()
            if record:
                observations.append(observation)
            actions.append(action)
            if self.env.step(action) >= self.env.task.max_reward:
                break
            if record:
                observation = self.env.observe()
        return observations, np.stack(actions)

    def check(self, seed: int) -> tuple[np.ndarray, DemoAttempt]:
        """Runs the expert from `seed` without rendering: (actions (T, 4) float32, attempt)."""
        start = time.perf_counter()
        _, actions = self._run(seed, record=False)
        return actions, DemoAttempt(seed=seed, platform_height=0.0, success=self.env.success,
                                    stages_completed=int(self.env.success), plan_seconds=time.perf_counter() - start,
                                    record_seconds=0.0)

    def record(self, seed: int) -> tuple[dict | None, DemoAttempt]:
        """One expert demonstration from `seed`, rendered at every step and kept only if it succeeded: (episode
        or None, attempt); the episode is `DemoRecorder.record`'s dict (state (T, 9), action (T, 4))."""
        start = time.perf_counter()
        try:
            observations, actions = self._run(seed, record=True)
        except PointCloudError as error:
            return None, DemoAttempt(seed=seed, platform_height=0.0, success=False, stages_completed=0,
                                     plan_seconds=0.0, record_seconds=time.perf_counter() - start,
                                     unrecordable=str(error))
        success = self.env.success
        attempt = DemoAttempt(seed=seed, platform_height=0.0, success=success, stages_completed=int(success),
                              plan_seconds=0.0, record_seconds=time.perf_counter() - start,
                              held_point_cloud_steps=self.env.held_point_cloud_steps)
        if not success:
            return None, attempt
        return episode_dict(self.config, observations, actions, self.env.instruction, seed, 0.0), attempt


def demo_recorder(config: SimConfig, assumed_platform_height: float | None = None):
    """The demonstration recorder of `config.suite`."""
    if config.metaworld:
        if assumed_platform_height is not None:
            raise ValueError("a height-blind scripted policy (assumed_platform_height) is gym-aloha's only")
        return MetaWorldDemoRecorder(config)
    return DemoRecorder(config, assumed_platform_height)


def episode_dict(config: SimConfig, observations, actions: np.ndarray, instruction: str, seed: int,
                 platform_height: float) -> dict:
    """The writer's dict of one demonstration (`DemoRecorder.record`)."""
    episode = {
        "images": {c: np.stack([o.images[c] for o in observations]) for c in config.cameras},
        "state": np.stack([o.state for o in observations]).astype(np.float32),
        "action": np.asarray(actions, np.float32),
        "language_instruction": instruction,
        "file_path": demo_file_path(config, seed, platform_height),
    }
    if config.has_point_cloud:
        # Only the sampled points themselves (no padding repeats): N varies per step, as the schema allows.
        episode["point_cloud"] = [o.point_cloud[o.point_mask] for o in observations]
    return episode
