"""Simulation work for tests/test_sim.py, run in a spawned worker process.

TensorFlow (imported by the data tests in the pytest process) and MuJoCo's EGL renderer
crash (segfault) when they share a process, so everything that touches MuJoCo runs here
and returns plain Python/numpy data.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

# The arms stay in these clouds (robot_filter "none", as before the self-filter): what these workers check is
# not the filter (tests/test_sim_height.py is), and a 48x64 self-filtered crop empties once the cube is held.
TINY = dict(cameras=("top",), image_size=(48, 64), num_points=256, robot_filter="none")


def box_point_cloud(seed: int) -> dict:
    from pointvla_jax.sim import camera
    from pointvla_jax.sim.config import SimConfig
    from pointvla_jax.sim.env import AlohaSimEnv

    env = AlohaSimEnv(SimConfig(task="transfer_cube", **TINY))
    observation = env.reset(seed)
    box = env.physics.named.data.xpos["box"].copy()
    # A finer depth render than the observation's, for a few-millimetre check of the cube's top face.
    raw = camera.world_points(env.physics, ["top"], (240, 320))
    near = raw[np.all(np.abs(raw[:, :2] - box[:2]) < 0.03, axis=1) & (raw[:, 2] > 0.005)]
    top = near[near[:, 2] > 0.035]
    return {"box": box, "top_centroid": top.mean(axis=0), "top_count": len(top), "near_max_z": near[:, 2].max(),
            "cloud": observation.point_cloud, "mask": observation.point_mask, "image": observation.images["top"],
            "state": observation.state}


def scripted_episode(task: str, seed: int) -> dict:
    from pointvla_jax.sim.config import SimConfig
    from pointvla_jax.sim.env import AlohaSimEnv
    from pointvla_jax.sim.rollout import ReplayPolicy, run_episode
    from pointvla_jax.sim.scripted import ScriptedDemonstrator

    config = SimConfig(task=task, **TINY)
    plan = ScriptedDemonstrator(config).plan(seed)
    result = run_episode(AlohaSimEnv(config), ReplayPolicy(plan.joint_actions, chunk_size=100), seed)
    return {"plan_shape": plan.joint_actions.shape, **result.summary()}


def object_heights(task: str, platform_height: float, steps: int = 100) -> dict:
    from pointvla_jax.sim.config import SimConfig, Variant
    from pointvla_jax.sim.env import AlohaSimEnv

    heights = {}
    for variant in (Variant(), Variant("height", platform_height=platform_height)):
        env = AlohaSimEnv(SimConfig(task=task, cameras=("top",), image_size=(48, 64), point_cloud_cameras=(),
                                    variant=variant))
        observation = env.reset(3)
        for _ in range(steps):
            env.step(observation.state)  # hold the start pose while the objects settle
        heights[variant.kind] = [float(env.physics.named.data.xpos[o][2]) for o in env.task.objects]
    return heights


def photo_scene() -> dict:
    from pointvla_jax.sim.config import SimConfig, Variant
    from pointvla_jax.sim.env import AlohaSimEnv
    from pointvla_jax.sim.rollout import HoldPolicy, ReplayPolicy, run_episode
    from pointvla_jax.sim.scripted import ScriptedDemonstrator

    config = SimConfig(task="transfer_cube", variant=Variant("photo"), **TINY)
    env = AlohaSimEnv(config)
    env.reset(0, observe=False)
    model = env.physics.model
    body = model.name2id("box", "body")
    geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] == body]
    plate = model.name2id("box_photo", "geom")
    hold = run_episode(env, HoldPolicy(), seed=0, max_steps=150)
    plan = ScriptedDemonstrator(config).plan(0)  # the scripted policy "grasps" the plate
    grasping = run_episode(env, ReplayPolicy(plan.joint_actions), seed=0)
    return {"geom_names": [model.id2name(g, "geom") for g in geoms],
            "contype": [int(model.geom_contype[g]) for g in geoms],
            "conaffinity": [int(model.geom_conaffinity[g]) for g in geoms],
            "plate_size": model.geom_size[plate].copy(), "plate_z": float(env.physics.named.data.xpos["box"][2]),
            "hold": hold.summary(), "grasping": grasping.summary()}


def trivial_rollout(mode: str, video_path: str) -> dict:
    from pointvla_jax.sim.config import SimConfig
    from pointvla_jax.sim.env import AlohaSimEnv
    from pointvla_jax.sim.execution import ExecutionConfig
    from pointvla_jax.sim.rollout import HoldPolicy, run_episode, save_video

    class CountingHold(HoldPolicy):
        def __init__(self):
            super().__init__(chunk_size=10)
            self.seen = []

        def act(self, observation):
            self.seen.append((observation.step, observation.point_cloud.shape, observation.images["top"].shape))
            return super().act(observation)

    policy = CountingHold()
    execution = ExecutionConfig(mode, execute_steps=5) if mode == "chunk" else ExecutionConfig(mode, query_every=4)
    result = run_episode(AlohaSimEnv(SimConfig(task="insertion", **TINY)), policy, seed=1, execution=execution,
                         max_steps=20, video_camera="angle", video_size=(48, 64), video_every=2)
    save_video(result.frames, video_path, fps=25)
    return {"summary": result.summary(), "rewards": result.rewards, "frames": result.frames, "seen": policy.seen}


def demo_alignment(seed: int) -> dict:
    """Records a demo, then replays its actions in closed loop (chunk execution and ACT's temporal
    ensembling); returns what each policy query saw next to what the demo recorded for that step."""
    from pointvla_jax.sim.config import SimConfig
    from pointvla_jax.sim.demos import DemoRecorder
    from pointvla_jax.sim.env import AlohaSimEnv
    from pointvla_jax.sim.execution import ExecutionConfig
    from pointvla_jax.sim.rollout import ReplayPolicy, run_episode

    config = SimConfig(task="transfer_cube", **TINY)
    episode, attempt = DemoRecorder(config).record(seed)
    assert episode is not None, attempt

    class SeeingReplay(ReplayPolicy):
        def __init__(self, actions):
            super().__init__(actions, chunk_size=50)
            self.seen = []

        def act(self, observation):
            self.seen.append((observation.step, observation.state.copy(), observation.images["top"].copy()))
            return super().act(observation)

    out = {"demo_state": episode["state"], "demo_image": episode["images"]["top"], "demo_action": episode["action"]}
    for name, execution in (("chunk", ExecutionConfig("chunk", execute_steps=25)),
                            ("temporal_ensemble", ExecutionConfig("temporal_ensemble", query_every=5))):
        policy = SeeingReplay(episode["action"])
        result = run_episode(AlohaSimEnv(config), policy, seed, execution, stop_on_success=False)
        out[name] = {"summary": result.summary(), "seen": policy.seen}
    return out
