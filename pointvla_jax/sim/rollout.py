"""The episode interface of a policy and the closed-loop episode loop an evaluation drives.

Any checkpoint becomes an `EpisodePolicy` by wrapping its inference in two methods (`eval.policy.VLAPolicy`
does it for any `pointvla_jax.policy.BasePolicy`):

    class MyPolicy:
        def reset(self, seed: int) -> None: ...            # new episode (e.g. reseed diffusion noise)
        def act(self, observation: Observation) -> np.ndarray:
            ...                                            # (T, 14) float32 joint-space chunk

    result = run_episode(make_env(SimConfig(...)), MyPolicy(), seed=0,
                         execution=ExecutionConfig("temporal_ensemble"), video_camera="top")
    save_video(result.frames, "episode_0.mp4")

The environment renders an observation only when the executor asks for a new chunk.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Protocol, runtime_checkable

import numpy as np

from pointvla_jax.sim.config import SimConfig
from pointvla_jax.sim.execution import ExecutionConfig, LatencyExecutor, seam_metrics
from pointvla_jax.sim.observation import Observation
from pointvla_jax.sim.photo import PhotoCriterion, PhotoMonitor
from pointvla_jax.sim.tasks import ACTION_DIM


def make_env(config: SimConfig):
    """The environment of `config.suite`: `env.AlohaSimEnv` or `metaworld_env.MetaWorldEnv` (both give the
    episode loop reset / step / observe / render and an Observation)."""
    if config.metaworld:
        from pointvla_jax.sim.metaworld_env import MetaWorldEnv

        return MetaWorldEnv(config)
    from pointvla_jax.sim.env import AlohaSimEnv

    return AlohaSimEnv(config)


@runtime_checkable
class EpisodePolicy(Protocol):
    def reset(self, seed: int) -> None:
        """Called before every episode with the episode's seed."""

    def act(self, observation: Observation) -> np.ndarray:
        """A (T, A) float action chunk (gym-aloha: 14 joint targets; Meta-World: 4); row 0 is for
        `observation.step`. Under the "rtc" execution it is called as `act(observation,
        realtime=RealtimeChunking(...))` (robot units)."""


@dataclasses.dataclass
class EpisodeResult:
    """The outcome of one episode.

    Attributes:
      success: the task was solved (max reward reached); in the photo variant, the photo criterion.
      stages_completed: the highest reward stage reached (0..4, gym-aloha's sub-steps; Meta-World 0 or 1).
      rewards: (length,) float32 reward of every executed step.
      length: control steps executed.
      num_queries: policy calls.
      seed: the episode's seed.
      platform_height: the episode's platform height in metres (0 without platforms).
      photo: the photo monitor's report (photo variant only), else None.
      frames: (F, H, W, 3) uint8 video frames when a video camera was given, else None.
      smoothness: `execution.seam_metrics` of the executed actions (max_seam_jump, mean_seam_jump,
        median_chunk_step, num_seams) and waiting_steps, the steps the arm held waiting for a chunk.
    """

    success: bool
    stages_completed: int
    rewards: np.ndarray
    length: int
    num_queries: int
    seed: int
    platform_height: float = 0.0
    photo: dict | None = None
    frames: np.ndarray | None = None
    smoothness: dict | None = None
    held_point_cloud_steps: int = 0
    empty_point_cloud_steps: int = 0

    def summary(self) -> dict:
        """JSON-ready fields (no frames, no per-step rewards)."""
        return {"success": bool(self.success), "stages_completed": int(self.stages_completed),
                "length": int(self.length), "num_queries": int(self.num_queries), "seed": int(self.seed),
                "platform_height": float(self.platform_height), "return": float(self.rewards.sum()),
                "photo": self.photo, "held_point_cloud_steps": int(self.held_point_cloud_steps),
                "empty_point_cloud_steps": int(self.empty_point_cloud_steps), **(self.smoothness or {})}


def run_episode(env, policy: EpisodePolicy, seed: int, execution: ExecutionConfig | None = None,
                max_steps: int | None = None, stop_on_success: bool = True, video_camera: str | None = None,
                video_size: tuple[int, int] = (240, 320), video_every: int = 1,
                photo_criterion: PhotoCriterion | None = None) -> EpisodeResult:
    """Runs one closed-loop episode of `policy` in `env` (a `make_env` environment).

    Args:
      seed: the episode's seed (object poses, point sampling; passed to `policy.reset`).
      execution: chunk execution, temporal ensembling, or with an inference delay sync, async or rtc
        (`execution.ExecutionConfig`; the simulator runs on while a chunk is being computed).
      max_steps: None: the config's episode length.
      stop_on_success: end at the first step with the maximal reward (not in the photo
        variant, which has no reward and is judged over the whole episode).
      video_camera: a scene camera to record every `video_every`-th step at `video_size` (H, W).
    """
    if video_every < 1:
        raise ValueError(f"video_every must be positive, got {video_every}")
    max_steps = max_steps or env.config.max_steps
    photo = env.config.variant.kind == "photo"
    executor = LatencyExecutor(execution or ExecutionConfig())
    policy.reset(seed)
    env.reset(seed, observe=False)
    monitor = PhotoMonitor(env.physics, env.task, photo_criterion or PhotoCriterion()) if photo else None
    rewards, frames, queries, actions, sources = [], [], 0, [], []
    for step in range(max_steps):
        if video_camera is not None and step % video_every == 0:
            frames.append(env.render(video_camera, video_size))
        if executor.needs_query(step):
            realtime = executor.realtime(step)
            observation = env.observe()
            chunk = policy.act(observation) if realtime is None else policy.act(observation, realtime=realtime)
            executor.add_chunk(step, chunk)
            queries += 1
        action, source = executor.action(step)
        actions.append(action)
        sources.append(source)
        rewards.append(env.step(action))
        if monitor is not None:
            monitor.update(env.physics, env.robot_state())
        if stop_on_success and not photo and rewards[-1] >= env.task.max_reward:
            break
    rewards = np.asarray(rewards, np.float32)
    stages = int(rewards.max(initial=0))
    success = monitor.success if photo else stages >= env.task.max_reward
    return EpisodeResult(success=bool(success), stages_completed=stages, rewards=rewards, length=len(rewards),
                         num_queries=queries, seed=seed, platform_height=env.platform_height,
                         photo=monitor.report() if photo else None,
                         held_point_cloud_steps=env.held_point_cloud_steps,
                         empty_point_cloud_steps=env.empty_point_cloud_steps,
                         frames=np.stack(frames) if frames else None,
                         smoothness={**seam_metrics(np.stack(actions), np.asarray(sources)),
                                     "waiting_steps": int(executor.waiting_steps)})


def save_video(frames: np.ndarray, path: str, fps: int = 50) -> str:
    """Writes (F, H, W, 3) uint8 frames as .mp4 (imageio-ffmpeg) or .gif, by the path's extension."""
    import imageio.v2 as imageio  # only where videos are written

    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or len(frames) == 0:
        raise ValueError(f"frames must be a non-empty (F, H, W, 3) uint8 array, got {frames.shape} {frames.dtype}")
    extension = os.path.splitext(path)[1].lower()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    if extension == ".mp4":
        # H.264 wants even sizes; macro_block_size=1 keeps the frames as rendered.
        imageio.mimwrite(path, list(frames), fps=fps, macro_block_size=1)
    elif extension == ".gif":
        imageio.mimwrite(path, list(frames), duration=1000.0 / fps, loop=0)
    else:
        raise ValueError(f"video path must end in .mp4 or .gif, got {path!r}")
    return path


class ReplayPolicy:
    """Replays a fixed (T, 14) joint trajectory chunk by chunk (a reference policy, e.g. a recorded demo)."""

    def __init__(self, actions: np.ndarray, chunk_size: int = 50):
        self.actions = np.asarray(actions, np.float32)
        if self.actions.ndim != 2 or self.actions.shape[1] != 14:
            raise ValueError(f"actions must have shape (T, 14), got {self.actions.shape}")
        self.chunk_size = chunk_size

    def reset(self, seed: int) -> None:
        del seed

    def act(self, observation: Observation, realtime=None) -> np.ndarray:
        del realtime  # a recorded trajectory has nothing to guide
        start = min(observation.step, len(self.actions) - 1)
        chunk = self.actions[start:start + self.chunk_size]
        # Past the end, hold the last action.
        pad = np.repeat(self.actions[-1:], self.chunk_size - len(chunk), axis=0)
        return np.concatenate([chunk, pad])


class HoldPolicy:
    """Keeps the robot where it is: every chunk repeats the observed robot state (a do-nothing baseline)."""

    def __init__(self, chunk_size: int = 50):
        self.chunk_size = chunk_size

    def reset(self, seed: int) -> None:
        del seed

    def act(self, observation: Observation, realtime=None) -> np.ndarray:
        del realtime
        # The robot part only: a state with object poses (SimConfig.object_state) is longer than an action.
        return np.repeat(observation.state[None, :ACTION_DIM], self.chunk_size, axis=0)
