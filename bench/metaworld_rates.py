"""Meta-World's rates on this machine (issue 36): physics steps, observations (RGB + depth → the cloud), expert
demonstrations, and a closed-loop evaluation of an export. (Not bench/metaworld.py: the script's folder comes
first on sys.path, and that name would hide the metaworld package.)

  python bench/metaworld_rates.py [--tasks pick-place shelf-place ...] [--episodes 3] [--steps 200]
                            [--export DIR [--control]] [--output FILE]

Per task (default 4 of DP3's 22, one per group and stick-pull): Meta-World's own `step` alone (an action of
zeros); `MetaWorldEnv.observe()` at configs/metaworld.py's observation (corner2 RGB 128x128, its depth 128x128,
crop, 512 farthest points) split into RGB, depth and the pipeline; the scripted expert's demonstrations as
make_demos records them (`MetaWorldDemoRecorder.record`, episodes per minute). With --export, the policy's
closed loop on each task (`eval.closed_loop.run_scenes`, configs/metaworld.py's execution, `:control`'s with
--control) in episodes per minute and its
queries' latency, and the extrapolation to a 22-task, 20-episode evaluation (the issue's bar: <= 30 min).
Prints the CPU and load average; writes bench/results/metaworld_rates.json.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from machine import describe_machine, machine_line, write_result  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)  # configs/metaworld.py
DEFAULT_TASKS = ("pick-place", "basketball", "shelf-place", "stick-pull")


def _median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1000 * float(np.median(times))


def bench_task(task: str, episodes: int, steps: int) -> dict:
    from configs import metaworld
    from pointvla_jax.eval.config import sim_scenes
    from pointvla_jax.sim.demos import MetaWorldDemoRecorder

    config = metaworld.get_config()
    config.eval.sim.tasks = (task,)
    sim_config = sim_scenes(config, use_points=True)[0].sim
    recorder = MetaWorldDemoRecorder(sim_config)
    env = recorder.env
    env.reset(0, observe=False)
    start = time.perf_counter()
    for _ in range(steps):
        env.step(np.zeros(4))
    step_ms = 1000 * (time.perf_counter() - start) / steps
    env.reset(1, observe=False)
    camera = "corner2"
    rgb_ms = _median_ms(lambda: env.render(camera, sim_config.image_size), 20)
    depth = env.render_depth(camera, sim_config.image_size)
    depth_ms = _median_ms(lambda: env.render_depth(camera, sim_config.image_size), 20)
    pipeline_ms = _median_ms(lambda: env._point_cloud({camera: depth}, None), 20)
    observe_ms = _median_ms(env.observe, 20)
    start, kept, lengths = time.perf_counter(), 0, []
    for seed in range(episodes):
        episode, attempt = recorder.record(seed)
        kept += episode is not None
        lengths.append(len(episode["action"]) if episode is not None else 0)
    demo_seconds = time.perf_counter() - start
    recorder.close()
    return {"step_ms": step_ms, "steps_per_s": 1000 / step_ms, "rgb_ms": rgb_ms, "depth_ms": depth_ms,
            "pipeline_ms": pipeline_ms, "observe_ms": observe_ms, "demo_attempts": episodes, "demos_kept": kept,
            "demo_mean_length": float(np.mean(lengths)), "demo_episodes_per_min": 60 * episodes / demo_seconds}


def bench_eval(export: str, control: bool, tasks, episodes: int) -> dict:
    from configs import metaworld
    from pointvla_jax.eval.closed_loop import run_scenes
    from pointvla_jax.eval.config import camera_map, sim_scenes
    from pointvla_jax.eval.policy import VLAPolicy, load_for_eval

    config = metaworld.get_config("control" if control else None)
    config.checkpoint = export
    config.eval.sim.tasks = tuple(tasks)
    loaded = load_for_eval(config)
    scenes = sim_scenes(config, loaded.use_points, loaded.metadata["state_dim"])
    policy = VLAPolicy(loaded, camera_map(config))
    start = time.perf_counter()
    results = run_scenes(policy, scenes, episodes, config.eval.sim, progress=False)
    seconds = time.perf_counter() - start
    queries = sum(e["num_queries"] for scene in results.values() for e in scene["episodes"])
    steps = sum(e["length"] for scene in results.values() for e in scene["episodes"])
    per_episode = seconds / (episodes * len(scenes))
    return {"export": export, "control": control, "episodes": episodes * len(scenes), "seconds": seconds,
            "episodes_per_min": 60 / per_episode, "steps_per_s": steps / seconds, "queries": queries,
            "seconds_per_query_incl_steps": seconds / max(queries, 1),
            "full_22_task_20_episode_minutes": 22 * 20 * per_episode / 60,
            "success_rate": {name: scene["success_rate"] for name, scene in results.items()}}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS))
    parser.add_argument("--episodes", type=int, default=3, help="expert demos (and evaluation episodes) per task")
    parser.add_argument("--steps", type=int, default=200, help="physics steps timed per task")
    parser.add_argument("--export", default="", help="an export to time in closed loop")
    parser.add_argument("--control", action="store_true", help="the export is configs/metaworld.py:control's")
    parser.add_argument("--output", default=os.path.join(REPO, "bench", "results", "metaworld_rates.json"))
    args = parser.parse_args(argv)
    machine = describe_machine()
    print(machine_line(machine), f"load before {os.getloadavg()[0]:.2f}")
    result = {"machine": machine, "tasks": {}}
    for task in args.tasks:
        out = bench_task(task, args.episodes, args.steps)
        result["tasks"][task] = out
        print(f"{task:18s} step {out['step_ms']:.2f} ms ({out['steps_per_s']:.0f}/s)  "
              f"observe {out['observe_ms']:.1f} ms (rgb {out['rgb_ms']:.1f}, depth {out['depth_ms']:.1f}, "
              f"cloud {out['pipeline_ms']:.1f})  demos {out['demo_episodes_per_min']:.1f}/min "
              f"({out['demos_kept']}/{out['demo_attempts']} kept, {out['demo_mean_length']:.0f} steps)")
    if args.export:
        out = bench_eval(args.export, args.control, args.tasks, args.episodes)
        result["evaluation"] = out
        print(f"closed loop: {out['episodes_per_min']:.2f} episodes/min, {out['steps_per_s']:.0f} steps/s, "
              f"{out['seconds_per_query_incl_steps'] * 1000:.0f} ms a query (with its steps); a 22-task x 20-episode "
              f"evaluation: {out['full_22_task_20_episode_minutes']:.1f} min")
    result["load_after"] = os.getloadavg()[0]
    print(f"load after {result['load_after']:.2f}")
    write_result(args.output, result)


if __name__ == "__main__":
    main()
