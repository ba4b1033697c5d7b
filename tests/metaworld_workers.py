"""Meta-World work for tests/test_metaworld.py, run in a spawned worker process (MuJoCo's EGL renderer and
TensorFlow crash when they share a process; see tests/sim_workers.py). Returns plain Python/numpy data."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from pointvla_jax.sim import metaworld_tasks  # noqa: E402

SIZE = (64, 64)


def config(task: str = "pick-place", **changes):
    from pointvla_jax.sim.config import SimConfig

    values = dict(suite="metaworld", task=task, cameras=("corner2",), image_size=SIZE,
                  point_cloud_cameras=("corner2",), num_points=256, sampling="farthest", robot_filter="none",
                  crop_low=metaworld_tasks.DEFAULT_CROP_LOW, crop_high=metaworld_tasks.DEFAULT_CROP_HIGH)
    return SimConfig(**(values | changes))


def metaworld_task_names() -> list[str]:
    import metaworld

    return list(metaworld.MT1.ENV_NAMES)


def seeds_fix_configurations(task: str) -> dict:
    """The 39-D observation (object and goal) after reset with seeds 7, 7 (another env) and 8."""
    from pointvla_jax.sim.metaworld_env import MetaWorldEnv

    first, second = MetaWorldEnv(config(task)), MetaWorldEnv(config(task))
    out = {}
    for name, env, seed in (("a", first, 7), ("b", second, 7), ("c", first, 8)):
        observation = env.reset(seed)
        out[name] = {"objects": env._observation_39[4:18].copy(), "goal": env._observation_39[36:39].copy(),
                     "state": observation.state, "image": observation.images["corner2"]}
    data = first.physics.data
    out["sites"] = np.concatenate([data.body("hand").xpos, data.site("rightEndEffector").xpos,
                                   data.site("leftEndEffector").xpos])
    out["camera_up_z"] = [float(data.cam_xmat[i].reshape(3, 3)[2, 1]) for i in range(first.physics.model.ncam)
                          if first.physics.model.cam_bodyid[i] == 0]  # the fixed cameras
    out["corner2_position"] = data.cam_xpos[2].copy()
    for env in (first, second):
        env.close()
    return out


def depth_against_mujoco_rays(task: str, seed: int) -> dict:
    """Every 7th pixel of corner2's depth render deprojected by the pipeline's camera, against MuJoCo's own ray
    cast (mj_ray) from the camera through the same point: (deprojected range, ray range, body hit) per pixel,
    and the observation's cloud."""
    import mujoco

    from pointvla_jax.core.cameras import deproject
    from pointvla_jax.sim import camera as cam
    from pointvla_jax.sim.metaworld_env import MetaWorldEnv

    env = MetaWorldEnv(config(task))
    observation = env.reset(seed)
    model, data = env.physics
    depth = env.render_depth("corner2", (96, 96))
    camera = cam.depth_camera(env.physics, "corner2", (96, 96))
    valid = depth < camera.max_depth
    sample = np.zeros_like(valid)
    sample.reshape(-1)[::7] = True
    keep = sample & valid
    points = deproject(camera, np.where(keep, depth, 0.0).astype(np.float32))
    origin = data.cam_xpos[cam.camera_id(env.physics, "corner2")].copy()
    ranges, rays, geoms = [], [], []
    geom_id = np.zeros(1, np.int32)
    visible = np.array(mujoco.MjvOption().geomgroup, np.uint8)  # the groups a render draws (0-2), not collision-only
    for point in points.astype(np.float64):
        direction = (point - origin) / np.linalg.norm(point - origin)
        distance = mujoco.mj_ray(model, data, origin, direction, visible, 1, -1, geom_id)
        ranges.append(np.linalg.norm(point - origin))
        rays.append(distance)
        geoms.append(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, int(model.geom_bodyid[geom_id[0]])))
    env.close()
    return {"ranges": np.array(ranges), "rays": np.array(rays), "points": points, "geoms": geoms,
            "cloud": observation.point_cloud, "mask": observation.point_mask}


def expert_demonstration(task: str, seed: int) -> dict:
    from pointvla_jax.sim.demos import demo_recorder

    recorder = demo_recorder(config(task))
    episode, attempt = recorder.record(seed)
    _, checked = recorder.check(seed)
    recorder.close()
    return {"episode": episode, "attempt": attempt.__dict__, "checked": checked.__dict__}


def steps_past_the_episode(episode_len: int) -> dict:
    """Steps a 0-action past `episode_len`: the error and how many steps Meta-World itself took."""
    from pointvla_jax.sim.metaworld_env import MetaWorldEnv

    env = MetaWorldEnv(config(episode_len=episode_len))
    env.reset(0, observe=False)
    for _ in range(episode_len):
        env.step(np.zeros(4))
    try:
        env.step(np.zeros(4))
        error = ""
    except ValueError as caught:
        error = str(caught)
    out = {"error": error, "metaworld_steps": env._env.curr_path_length}
    env.close()
    return out


def still_episode(seed: int, max_steps: int) -> dict:
    """`rollout.run_episode` of a policy that never moves, in a Meta-World scene."""
    from pointvla_jax.sim.rollout import make_env, run_episode

    class Still:
        def reset(self, seed):
            del seed

        def act(self, observation, realtime=None):
            return np.zeros((8, 4), np.float32)

    env = make_env(config())
    result = run_episode(env, Still(), seed, max_steps=max_steps, video_camera="corner2", video_size=SIZE)
    env.close()
    return {**result.summary(), "frames": result.frames.shape}
