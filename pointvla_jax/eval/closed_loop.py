"""Closed-loop evaluation in the simulator: `num_episodes` seeds per configured task and scene variant.

    results = evaluate_sim(config)     # OUTPUT_DIR/sim.json (+ OUTPUT_DIR/videos/TASK_VARIANT_SEED.mp4)

Per scene (TASK/VARIANT): success rate (gym-aloha's stage 4; in the photo variant the photo
criterion of `pointvla_jax.sim.photo`), average stages completed (0..4), average episode length,
and every episode's summary (`EpisodeResult.summary`). Episode i of every scene uses seed
`eval.sim.first_seed + i`, so the 2D model and PointVLA meet the same initial scenes.

This process renders with MuJoCo's EGL: it must not import TensorFlow (they segfault together).
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np

from pointvla_jax.eval.config import (
    SIM_FILE,
    SWEEP_FILE,
    Scene,
    camera_map,
    check_execution_horizon,
    execution_config,
    inference_delays,
    sim_scenes,
)

SMOOTHNESS_KEYS = ("max_seam_jump", "mean_seam_jump", "median_chunk_step", "waiting_steps")


def summarize_episodes(episodes: list[dict]) -> dict:
    """Aggregates `EpisodeResult.summary()` dicts of one scene."""
    summary = {"num_episodes": len(episodes),
               "success_rate": float(np.mean([e["success"] for e in episodes])),
               "average_stages_completed": float(np.mean([e["stages_completed"] for e in episodes])),
               "average_length": float(np.mean([e["length"] for e in episodes])),
               # queries answered with an earlier cloud (`hold_last_point_cloud`): how often the crop was empty
               "episodes_with_held_point_clouds": sum(e.get("held_point_cloud_steps", 0) > 0 for e in episodes),
               "held_point_cloud_steps": sum(e.get("held_point_cloud_steps", 0) for e in episodes),
               # queries read as holding no points (`empty_point_cloud="no_points"`): the injector added nothing
               "episodes_with_empty_point_clouds": sum(e.get("empty_point_cloud_steps", 0) > 0 for e in episodes),
               "empty_point_cloud_steps": sum(e.get("empty_point_cloud_steps", 0) for e in episodes)}
    for key in SMOOTHNESS_KEYS:  # the per-episode values' mean (docs/realtime_chunking.md)
        if all(key in e for e in episodes):
            summary[f"average_{key}"] = float(np.mean([e[key] for e in episodes]))
    photo = [e["photo"] for e in episodes if e.get("photo")]
    if photo:
        summary["photo"] = {"criterion_met_rate": float(np.mean([e["success"] for e in episodes])),
                            "average_reaches": float(np.mean([p["reaches"] for p in photo])),
                            "average_grasp_attempts": float(np.mean([p["grasp_attempts"] for p in photo]))}
    return summary


def run_scenes(policy, scenes: list[Scene], num_episodes: int, sim_config, video_dir: str | None = None,
               progress: bool = True, on_scene_done=None, delay: int | None = None) -> dict:
    """Runs every scene's episodes with `policy` (a `rollout.EpisodePolicy`); returns {scene name: summary + episodes}.

    `sim_config` is `config.eval.sim` (seeds, episode length, execution, video settings); `delay` the
    inference delay in control steps (None: `sim_config.inference_delay`, one int).
    `on_scene_done(results)`, if given, is called with the scenes finished so far after each scene.
    """
    if "tensorflow" in sys.modules:  # a clear error instead of a segfault in the first render
        raise RuntimeError("TensorFlow is imported in this process and MuJoCo's EGL renderer crashes beside it: "
                           "run closed-loop evaluation in a process of its own (eval.py does)")
    from tqdm import tqdm

    from pointvla_jax.sim.rollout import make_env, run_episode, save_video

    execution = execution_config(sim_config, delay)
    results = {}
    bar = tqdm(total=len(scenes) * num_episodes, disable=not progress, unit="episode", dynamic_ncols=True)
    with bar:
        for scene in scenes:
            env = make_env(scene.sim)
            episodes = []
            for index in range(num_episodes):
                seed = int(sim_config.first_seed) + index
                bar.set_description(f"{scene.name} seed {seed}")
                result = run_episode(env, policy, seed, execution, max_steps=sim_config.max_steps or None,
                                     video_camera=sim_config.video_camera if video_dir else None,
                                     video_size=tuple(sim_config.video_size), video_every=sim_config.video_every)
                summary = result.summary()
                if video_dir and result.frames is not None:
                    name = f"{scene.name.replace('/', '_')}_{seed}.{sim_config.video_format}"
                    summary["video"] = save_video(result.frames, os.path.join(video_dir, name),
                                                  fps=max(1, scene.sim.control_hz // sim_config.video_every))
                episodes.append(summary)
                bar.update(1)
                bar.set_postfix(success=f"{np.mean([e['success'] for e in episodes]):.2f}")
            env.close()
            results[scene.name] = {"task": scene.sim.task, "variant": scene.sim.variant.name,
                                   **summarize_episodes(episodes), "episodes": episodes}
            if on_scene_done is not None:
                on_scene_done(results)
    return results


def evaluate_sim(config) -> dict:
    """Closed-loop evaluation of `config.checkpoint`; writes OUTPUT_DIR/sim.json (and videos).

    With a sweep of delays (`eval.sim.inference_delay` a tuple of several) each delay d writes
    OUTPUT_DIR/delay_d/sim.json,
    and OUTPUT_DIR/sim_sweep.json holds {"execution", "delays", "scenes": {"SCENE@d=D": summary}} (returned
    with "mode" and "json", as a single delay's result is).
    """
    from pointvla_jax.eval.policy import VLAPolicy, policy_for_eval

    loaded = policy_for_eval(config)  # in process, or a client of config.eval.policy_server
    check_execution_horizon(config.eval.sim, int(loaded.metadata["action_horizon"]), "the policy's action horizon")
    # Checks tasks, variants, cameras and the state width before any rendering.
    scenes = sim_scenes(config, loaded.use_points, loaded.metadata["state_dim"])
    policy = VLAPolicy(loaded, camera_map(config))
    delays = inference_delays(config.eval.sim)
    if len(delays) == 1:  # `--config.eval.sim.inference_delay=10` arrives as (10,)
        return _evaluate_delay(config, loaded, policy, scenes, delays[0], config.output_dir)
    sweep = {"mode": "sim", "execution": config.eval.sim.execution, "delays": list(delays), "scenes": {}}
    for delay in delays:
        result = _evaluate_delay(config, loaded, policy, scenes, delay,
                                 os.path.join(config.output_dir, f"delay_{delay}"))
        sweep["scenes"].update({f"{name}@d={delay}": {k: v for k, v in scene.items() if k != "episodes"}
                                for name, scene in result["scenes"].items()})
    path = os.path.join(config.output_dir, SWEEP_FILE)
    with open(path, "w") as handle:
        json.dump(sweep, handle, indent=1)
    return {**sweep, "json": path}


def _evaluate_delay(config, loaded, policy, scenes, delay: int, output_dir: str) -> dict:
    ev = config.eval
    os.makedirs(output_dir, exist_ok=True)
    video_dir = os.path.join(output_dir, "videos") if ev.sim.video else None
    checkpoint = os.path.abspath(config.checkpoint) if config.checkpoint else ""
    header = {"mode": "sim", "checkpoint": checkpoint, "policy_server": ev.policy_server,
              "reasoning": bool(ev.reasoning),
              "num_episodes": int(config.num_episodes), "uses_point_cloud": loaded.use_points,
              "execution": ev.sim.execution, "execute_steps": int(ev.sim.execute_steps), "inference_delay": delay,
              "rtc": dict(ev.sim.rtc) if ev.sim.execution == "rtc" else None,
              "seeds": [int(ev.sim.first_seed) + i for i in range(config.num_episodes)]}
    path = os.path.join(output_dir, SIM_FILE)

    def write(scenes_done: dict, complete: bool) -> dict:
        # Rewritten after every scene, so an interrupted evaluation keeps the scenes it finished.
        result = {**header, "complete": complete, "scenes": scenes_done}
        with open(path + ".tmp", "w") as handle:
            json.dump(result, handle, indent=1)
        os.replace(path + ".tmp", path)
        return result

    scenes_out = run_scenes(policy, scenes, config.num_episodes, ev.sim, video_dir,
                            on_scene_done=lambda done: write(done, complete=len(done) == len(scenes)), delay=delay)
    result = write(scenes_out, complete=True)
    result["json"] = path
    return result
