"""Where make_demos' time goes in the height scene: `DemoRecorder.record` under cProfile on a few seeds.

    MUJOCO_GL=egl python experiments/sim/diagnostics/demo_profile.py [--episodes 2] [--first-seed 1000] \
        [--scene range|modes] [--top 30]

The recorder is what make_demos' worker process runs per attempt (plan and check without rendering, then the
replay that renders an observation at every step); the writer (TFDS, PNG encoding) runs in make_demos' parent
process and is not in this profile. Settings: configs/sim_height.py's demos (the top camera at 120x160, the depth
and the segmentation at 240x320, the arms' points removed, 1024 points); `--scene range` is the first height scene
(uniform 0-100 mm on a platform of the cube's footprint), `modes` the post scene of configs/sim_height.py.
Prints the seconds per episode (plan + check, recording) and the profile sorted by cumulative and by own time.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import time


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--first-seed", type=int, default=1000)
    parser.add_argument("--scene", choices=("range", "modes"), default="range")
    parser.add_argument("--top", type=int, default=30, help="rows of each profile table")
    args = parser.parse_args(argv)

    from configs import sim_height
    from pointvla_jax.sim.config import SimConfig, Variant
    from pointvla_jax.sim.demos import DemoRecorder

    variant = Variant("height_range", platform_height_range=(0.0, 0.1)) if args.scene == "range" \
        else Variant("height_range", **sim_height.SCENE)
    config = SimConfig(task="transfer_cube", cameras=("top",), image_size=(120, 160), depth_size=(240, 320),
                       point_cloud_cameras=("top",), num_points=1024, robot_filter="segmentation", variant=variant)
    recorder = DemoRecorder(config)
    profile = cProfile.Profile()
    started = time.perf_counter()
    profile.enable()
    attempts = [recorder.record(seed)[1] for seed in range(args.first_seed, args.first_seed + args.episodes)]
    profile.disable()
    total = time.perf_counter() - started
    print(f"{variant.name}: {total:.1f} s for {args.episodes} episodes ({total / args.episodes:.1f} s each)")
    for a in attempts:
        print(f"  seed {a.seed}: success {a.success}, plan + check {a.plan_seconds:.1f} s, "
              f"recording {a.record_seconds:.1f} s")
    for order in ("cumulative", "tottime"):
        out = io.StringIO()
        pstats.Stats(profile, stream=out).sort_stats(order).print_stats(args.top)
        print(out.getvalue())


if __name__ == "__main__":
    main()
