"""Does a policy read the height from its point cloud (or its image)? The same frame rendered at another height.

    python experiments/sim/diagnostics/height_swap.py --config configs/sim_height.py --export EXPORT \
        --swap point_cloud --output experiments/sim/results/height/swap_pointvla [--config.KEY=VALUE ...]
    python experiments/sim/diagnostics/height_swap.py --config configs/sim_height.py:control \
        --export EXPORT_2D --swap image --output experiments/sim/results/height/swap_control

For each seed (held out: from 4700000 by default) of the config's scene family, at height h (the seed's) and
h' = h + 100 mm (h - 100 mm above 100 mm: another mode), the sighted scripted plan at h is replayed to each
FRAME (before any contact: the arms stand where they would at either height) in two simulators, one with the
post at h and one at h'. The policy samples its chunk twice from the same state, prompt and noise: with the
frame's own observation at h, and with the input SWAP names (the point cloud or the image) taken from h'.
The yardstick is how much the demonstrations differ between the heights: the sighted plan at h against the
plan for h' (the planner told h', which is the sighted plan at h' until the first contact), over the same
chunk. Prints and writes (`--output`: swap.json, swap.png) per seed and frame

    |own - swapped|   how far the swapped input moves the chunk (mean over the chunk's steps and joints)
    |demo h - demo h'|  how far the demonstrations move between the two heights
    |own - demo h|    the chunk's error against its own demonstration

and the ratio of the means of the first two (issue 24 asks >= 0.5 of the point cloud swap of PointVLA, where
the image swap moves the 2D control's chunk by less).
"""

import dataclasses
import json
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from absl import app, flags  # noqa: E402
from ml_collections import config_flags  # noqa: E402

from pointvla_jax.cli.config import config_from_flag  # noqa: E402
from pointvla_jax.cli.config_path import add_config_package_to_path  # noqa: E402
from pointvla_jax.eval.config import camera_map, sim_scenes  # noqa: E402
from pointvla_jax.eval.policy import VLAPolicy, load_for_eval  # noqa: E402
from pointvla_jax.sim.env import AlohaSimEnv  # noqa: E402
from pointvla_jax.sim.scripted import ScriptedDemonstrator  # noqa: E402

SWAPPABLE = ("point_cloud", "image")
HEIGHT_STEP = 0.1  # metres between h and h' (the scene's modes are 100 mm apart)


def other_height(height: float) -> float:
    """h' for h: 100 mm higher, or lower once that would leave the scene's 0-200 mm range."""
    return height + HEIGHT_STEP if height < HEIGHT_STEP else height - HEIGHT_STEP


def observe_at(env: AlohaSimEnv, seed: int, height: float, actions: np.ndarray, frames: tuple[int, ...]) -> dict:
    """{frame: Observation} of `actions` replayed from `seed`'s reset with the post at `height`."""
    env.reset(seed, observe=False, platform_height=height)
    observed = {}
    for step in range(max(frames) + 1):
        if step in frames:
            observed[step] = env.observe()
        env.step(actions[step])
    return observed


config_flags.DEFINE_config_file("config", None, "The training config of --export (its eval.sim scene).")
flags.DEFINE_string("export", None, "The policy's export directory.")
flags.DEFINE_enum("swap", "point_cloud", list(SWAPPABLE), "The input taken from the other height.")
flags.DEFINE_integer("first_seed", 4_700_000, "The first seed (no demo has seeds this high).")
flags.DEFINE_integer("seeds", 12, "How many seeds.")
flags.DEFINE_list("frames", ["0", "60", "100"],
                  "Control steps before the first contact (the right gripper reaches the cube at step 130).")
flags.DEFINE_string("output", "", "A directory for swap.json and swap.png.")
flags.mark_flags_as_required(["config", "export"])


def main(argv) -> int:
    if len(argv) > 1:
        raise SystemExit(f"unexpected arguments: {argv[1:]}")
    args = flags.FLAGS
    config = config_from_flag(args["config"], "height_swap")
    with config.unlocked():
        config.checkpoint = args.export
    policy = load_for_eval(config)
    if args.swap == "point_cloud" and not policy.use_points:
        raise SystemExit(f"{args.export}: this policy reads no point cloud; swap its image instead")
    scene = sim_scenes(config, use_points=policy.use_points)[0]
    if scene.sim.variant.kind != "height_range":
        raise SystemExit(f"the height swap needs the height_range variant, not {scene.name}")
    sim_policy = VLAPolicy(policy, camera_map(config))
    horizon = policy.model.config.expert.horizon
    frames = tuple(sorted({int(f) for f in args.frames}))
    envs = AlohaSimEnv(scene.sim), AlohaSimEnv(scene.sim)
    sighted = ScriptedDemonstrator(scene.sim)
    rows, started = [], time.perf_counter()
    for index in range(args.seeds):
        seed = args.first_seed + index
        plan = sighted.plan(seed)
        height, swapped_height = plan.platform_height, other_height(plan.platform_height)
        other_plan = ScriptedDemonstrator(scene.sim, assumed_platform_height=swapped_height).plan(seed)
        own_views = observe_at(envs[0], seed, height, plan.joint_actions, frames)
        other_views = observe_at(envs[1], seed, swapped_height, plan.joint_actions, frames)
        for frame in frames:
            own = own_views[frame]
            swapped = dataclasses.replace(own, **(
                {"point_cloud": other_views[frame].point_cloud, "point_mask": other_views[frame].point_mask}
                if args.swap == "point_cloud" else {"images": other_views[frame].images}))
            chunks = []
            for observation in (own, swapped):
                sim_policy.reset(seed)  # the same noise for both
                chunks.append(np.asarray(sim_policy.act(observation)))
            demo = plan.joint_actions[frame:frame + horizon]
            other_demo = other_plan.joint_actions[frame:frame + horizon]
            rows.append({"seed": seed, "frame": frame, "height": height, "swapped_height": swapped_height,
                         "moved": float(np.abs(chunks[0] - chunks[1]).mean()),
                         "demo_difference": float(np.abs(demo - other_demo).mean()),
                         "own_error": float(np.abs(chunks[0][:len(demo)] - demo).mean())})
            print(f"seed {seed} frame {frame:3d} h {height * 1000:5.1f} mm -> {swapped_height * 1000:5.1f} mm: "
                  f"|own - swapped {args.swap}| {rows[-1]['moved']:.4f}  |demo h - demo h'| "
                  f"{rows[-1]['demo_difference']:.4f}  |own - demo h| {rows[-1]['own_error']:.4f}", flush=True)
        rate = (index + 1) / (time.perf_counter() - started)
        print(f"[{index + 1}/{args.seeds} seeds, {rate * 60:.1f} seeds/min]", flush=True)

    summary = {"export": args.export, "command": " ".join(sys.argv), "swap": args.swap, "frames": list(frames),
               "seeds": [args.first_seed, args.first_seed + args.seeds - 1], "per_frame": {}, "rows": rows}
    for frame in (*frames, "all"):
        picked = [r for r in rows if frame == "all" or r["frame"] == frame]
        moved, demo = (np.array([r[k] for r in picked]) for k in ("moved", "demo_difference"))
        summary["per_frame"][str(frame)] = {"moved": float(moved.mean()), "demo_difference": float(demo.mean()),
                                            "ratio": float(moved.mean() / demo.mean()),
                                            "own_error": float(np.mean([r["own_error"] for r in picked]))}
        print(f"frame {frame}: mean |own - swapped {args.swap}| {moved.mean():.4f}, mean |demo h - demo h'| "
              f"{demo.mean():.4f}, ratio {moved.mean() / demo.mean():.3f}")
    if args.output:
        os.makedirs(args.output, exist_ok=True)
        with open(os.path.join(args.output, "swap.json"), "w") as f:
            json.dump(summary, f, indent=2)
        plot(summary, os.path.join(args.output, "swap.png"))
        print(f"wrote {args.output}/swap.json and swap.png")
    return 0


def plot(summary: dict, path: str) -> None:
    """Per frame: how far the swap moves the chunk beside how far the demonstrations move between the heights."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frames = [str(f) for f in summary["frames"]]
    moved = [summary["per_frame"][f]["moved"] for f in frames]
    demo = [summary["per_frame"][f]["demo_difference"] for f in frames]
    x = np.arange(len(frames))
    figure, axes = plt.subplots(figsize=(6, 3.5))
    axes.bar(x - 0.2, moved, 0.4, label=f"|own - swapped {summary['swap']}|")
    axes.bar(x + 0.2, demo, 0.4, label="|demo h - demo h'|")
    axes.set_xticks(x, [f"frame {f}" for f in frames])
    axes.set_ylabel("mean |difference| (joint units)")
    export = os.path.normpath(summary["export"]).split(os.sep)
    axes.set_title(f"{os.path.join(*export[-2:])}: {summary['swap']} from 100 mm away", fontsize=9)
    axes.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


if __name__ == "__main__":
    add_config_package_to_path()  # `from configs import ...` in the config file
    app.run(main)
