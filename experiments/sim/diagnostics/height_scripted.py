"""Does the platform height decide success? The scripted policy that knows the height against height-blind ones,
per platform height, on TransferCube.

    MUJOCO_GL=egl python experiments/sim/diagnostics/height_scripted.py OUTPUT_DIR \
        [--heights 0 0.02 0.05 0.08 0.1 0.14] [--seeds 20] [--first-seed 4300000] [--assume 0 0.05]

Per height and seed, `DemoRecorder.check` (the scripted plan in the mocap scene, then its joint trajectory
replayed in the joint-space scene, the episode's success being the replay's) for:
- "sighted": the scripted policy that reads the true object poses, height included (make_demos' demonstrator);
- "blind@A": the same policy planning every grasp as if the platform were A metres high (`--assume`, repeatable;
  0 = the table, the shipped demos' scene; 0.05 = the middle of configs/sim_height.py's 0-100 mm range, the best
  constant guess of a policy trained on that range that cannot see the height). The x, y it reads are the true
  ones, so this is a policy that sees the image perfectly and the height not at all.

With `--cube-height M` (metres; gym-aloha's cube is 0.04 tall) the cube is made M tall for this run only: a what-if
of a flatter object (is the blind planners' tolerance narrower?), no scene variant of the package has it. Its
box geom is resized in the scene spec before the platform is added, and the task's rest height follows; only
platform heights > 0 (the platform variants) take it.

Height 0 is the standard scene (no platform). Writes OUTPUT_DIR/height_scripted.json: per policy and height the
successes, trials, Wilson 95% interval and the per-seed outcomes. Deterministic (no randomness but the seeds).
"""

from __future__ import annotations

import argparse
import json
import os
import time

from pointvla_jax.eval.compare import wilson_interval


def variant_for(height: float):
    from pointvla_jax.sim.config import Variant

    return Variant("standard") if height == 0 else Variant("height", platform_height=float(height))


def use_cube_height(height: float) -> None:
    """Makes TransferCube's cube `height` metres tall (its footprint kept) in every platform scene built after this
    call, in this process: its box geoms are resized in the spec before the platform (of the same footprint) is
    added, and the task's rest height (where the cube's centre starts and where the planner grasps) follows."""
    import dataclasses

    from pointvla_jax.sim import scenes, tasks

    add_platforms = scenes._add_platforms

    def resized_then_platforms(spec, task, variant):
        for geom in spec.body("box").geoms:
            geom.size = [geom.size[0], geom.size[1], height / 2]
        add_platforms(spec, task, variant)

    scenes._add_platforms = resized_then_platforms
    tasks.TASKS["transfer_cube"] = dataclasses.replace(tasks.TASKS["transfer_cube"], rest_heights=(height / 2,))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("output_dir")
    parser.add_argument("--heights", nargs="+", type=float, default=[0.0, 0.02, 0.05, 0.08, 0.1, 0.14])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--first-seed", type=int, default=4_300_000)
    parser.add_argument("--assume", nargs="+", type=float, default=[0.0, 0.05],
                        help="height-blind policies' assumed platform heights (metres)")
    parser.add_argument("--cube-height", type=float, default=None, metavar="M",
                        help="the cube made M metres tall for this run (a what-if; platform heights > 0 only)")
    args = parser.parse_args(argv)
    if args.seeds < 1 or any(h < 0 for h in args.heights + args.assume):
        raise SystemExit("--seeds must be positive and heights non-negative (metres)")
    if args.cube_height is not None:
        if not 0 < args.cube_height <= 0.1 or min(args.heights) <= 0:
            raise SystemExit("--cube-height needs 0 < M <= 0.1 (metres) and every --heights > 0 (platform scenes)")
        use_cube_height(args.cube_height)

    from pointvla_jax.sim.config import SimConfig
    from pointvla_jax.sim.demos import DemoRecorder

    os.makedirs(args.output_dir, exist_ok=True)
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    policies = {"sighted": None, **{f"blind@{a * 1000:g}mm": a for a in args.assume}}
    result = {"seeds": [seeds[0], seeds[-1]], "heights_mm": [h * 1000 for h in args.heights],
              "cube_height": args.cube_height or 0.04, "policies": {}}
    started = time.perf_counter()
    for height in args.heights:
        config = SimConfig(task="transfer_cube", cameras=("top",), image_size=(48, 64), point_cloud_cameras=(),
                           variant=variant_for(height))
        for name, assumed in policies.items():
            recorder = DemoRecorder(config, assumed_platform_height=assumed)
            outcomes = [bool(recorder.check(seed)[1].success) for seed in seeds]
            successes = sum(outcomes)
            low, high = wilson_interval(successes, len(outcomes))
            result["policies"].setdefault(name, {})[f"{height * 1000:g}mm"] = {
                "successes": successes, "trials": len(outcomes), "rate": successes / len(outcomes),
                "wilson95": [round(low, 3), round(high, 3)], "outcomes": outcomes}
            print(f"{height * 1000:5.0f} mm {name:>12}: {successes}/{len(outcomes)} "
                  f"[{low:.2f}, {high:.2f}]  ({time.perf_counter() - started:.0f} s)", flush=True)
    result["seconds"] = round(time.perf_counter() - started, 1)
    with open(os.path.join(args.output_dir, "height_scripted.json"), "w") as f:
        json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
