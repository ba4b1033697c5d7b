"""Does the platform height decide success? The scripted policy that knows the height against height-blind ones,
per platform height, on TransferCube.

    MUJOCO_GL=egl python experiments/sim/diagnostics/height_scripted.py OUTPUT_DIR \
        [--heights 0 0.02 0.05 0.08 0.1 0.14] [--seeds 20] [--first-seed 4300000] [--assume 0 0.05]
        [--family LOW HIGH [--modes K --jitter M] [--margin M] [--slide M]]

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

With `--family LOW HIGH` the scene is the height_range family instead (`--modes K --jitter M` for its multimodal
form, `--margin` for a post, `--slide` for the pick that slides the cube off it; the `Variant` fields of the same
names) and the heights are not fixed: each seed's own height is drawn from the family (`Variant.platform_height_for`,
as in the demonstrations and closed loop), `--seeds` seeds from `--first-seed`; the results are per policy over all
those seeds ("drawn") and per mode (the seeds whose height is nearest that mode). Writes a PNG of the success of
blind@A against A beside the JSON, with the sighted planner's rate as a band: the best constant height's row is
what a height-blind policy could reach at most.

Height 0 is the standard scene (no platform). Writes OUTPUT_DIR/height_scripted.json: per policy and height the
successes, trials, Wilson 95% interval and the per-seed outcomes. Deterministic (no randomness but the seeds).
"""

from __future__ import annotations

import argparse
import json
import os
import time

from pointvla_jax.eval.compare import wilson_interval


def variant_for(height: float, margin: float = 0.0, slide: float = 0.0):
    """The fixed-height scene: the standard one at 0 (no platform, so `margin` and `slide` need a height > 0)."""
    from pointvla_jax.sim.config import Variant

    if height == 0:
        if margin or slide:
            raise SystemExit("--margin and --slide need platform heights > 0 (or --family)")
        return Variant("standard")
    return Variant("height", platform_height=float(height), platform_margin=margin, pick_slide=slide)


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


def family_main(args) -> None:
    """The height_range family's measurement (`--family`): every policy on the same seeds, each at its own height."""
    import numpy as np

    from pointvla_jax.sim.config import SimConfig, Variant
    from pointvla_jax.sim.demos import DemoRecorder

    variant = Variant("height_range", platform_height_range=tuple(args.family), platform_height_modes=args.modes,
                      platform_height_jitter=args.jitter, platform_margin=args.margin, pick_slide=args.slide)
    if args.cube_height is not None:
        use_cube_height(args.cube_height)
    os.makedirs(args.output_dir, exist_ok=True)
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    heights = [variant.platform_height_for(s) for s in seeds]
    modes = np.linspace(*args.family, args.modes) if args.modes > 1 else None
    mode_of = [int(np.argmin(np.abs(modes - h))) for h in heights] if modes is not None else [0] * len(seeds)
    config = SimConfig(task="transfer_cube", cameras=("top",), image_size=(48, 64), point_cloud_cameras=(),
                       variant=variant)
    policies = {"sighted": None, **{f"blind@{a * 1000:g}mm": a for a in args.assume}}
    result = {"variant": variant.name, "variant_fields": {
                  "platform_height_range": list(args.family), "platform_height_modes": args.modes,
                  "platform_height_jitter": args.jitter, "platform_margin": args.margin, "pick_slide": args.slide},
              "seeds": [seeds[0], seeds[-1]], "heights_mm": [round(h * 1000, 2) for h in heights],
              "modes_mm": None if modes is None else [m * 1000 for m in modes], "mode_of_seed": mode_of,
              "cube_height": args.cube_height or 0.04, "policies": {}}
    started = time.perf_counter()

    def cell(outcomes):
        successes = sum(outcomes)
        low, high = wilson_interval(successes, len(outcomes))
        return {"successes": successes, "trials": len(outcomes), "rate": successes / len(outcomes),
                "wilson95": [round(low, 3), round(high, 3)]}

    for name, assumed in policies.items():
        recorder = DemoRecorder(config, assumed_platform_height=assumed)
        outcomes = [bool(recorder.check(seed)[1].success) for seed in seeds]
        entry = {"drawn": {**cell(outcomes), "outcomes": outcomes}}
        if modes is not None:
            for k, m in enumerate(modes):
                entry[f"mode_{m * 1000:g}mm"] = cell([o for o, j in zip(outcomes, mode_of) if j == k])
        result["policies"][name] = entry
        d = entry["drawn"]
        print(f"{name:>12}: {d['successes']}/{d['trials']} [{d['wilson95'][0]:.2f}, {d['wilson95'][1]:.2f}]  "
              + "  ".join(f"{k}: {v['successes']}/{v['trials']}" for k, v in entry.items() if k.startswith("mode"))
              + f"  ({time.perf_counter() - started:.0f} s)", flush=True)
    blind = {n: e["drawn"]["rate"] for n, e in result["policies"].items() if n != "sighted"}
    if blind:
        best = max(blind, key=blind.get)
        result["best_blind"] = {"policy": best, **{k: v for k, v in result["policies"][best]["drawn"].items()
                                                   if k != "outcomes"}}
    result["seconds"] = round(time.perf_counter() - started, 1)
    with open(os.path.join(args.output_dir, "height_scripted.json"), "w") as f:
        json.dump(result, f, indent=1)
    plot_family(result, os.path.join(args.output_dir, "height_scripted.png"))


def plot_family(result: dict, path: str) -> None:
    """blind@A's success over the drawn heights against A, Wilson 95% bars, the sighted planner's as a band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    blind = sorted((float(n[len("blind@"):-2]), e["drawn"]) for n, e in result["policies"].items() if n != "sighted")
    fig, ax = plt.subplots(figsize=(6, 3.6))
    sighted = result["policies"]["sighted"]["drawn"]
    ax.axhspan(*sighted["wilson95"], color="tab:green", alpha=0.2, label=f"sighted {sighted['successes']}/"
               f"{sighted['trials']} (95% interval)")
    if blind:
        xs = [a for a, _ in blind]
        rates = [c["rate"] for _, c in blind]
        errors = [[c["rate"] - c["wilson95"][0] for _, c in blind], [c["wilson95"][1] - c["rate"] for _, c in blind]]
        ax.errorbar(xs, rates, yerr=errors, fmt="o-", color="tab:red", capsize=3, label="blind@A (Wilson 95%)")
    ax.axhline(0.35, color="grey", ls="--", lw=1, label="35%")
    for m in result.get("modes_mm") or []:
        ax.axvline(m, color="grey", ls=":", lw=1)
    ax.set(xlabel="assumed platform height A (mm)", ylabel="success over the drawn heights", ylim=(0, 1.02),
           title=result["variant"])
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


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
    parser.add_argument("--family", nargs=2, type=float, default=None, metavar=("LOW", "HIGH"),
                        help="the height_range family (metres): heights drawn per seed instead of --heights")
    parser.add_argument("--modes", type=int, default=1, help="with --family: Variant.platform_height_modes")
    parser.add_argument("--jitter", type=float, default=0.0, help="with --family: Variant.platform_height_jitter")
    parser.add_argument("--margin", type=float, default=0.0, help="Variant.platform_margin (negative: a post)")
    parser.add_argument("--slide", type=float, default=0.0, help="Variant.pick_slide (metres)")
    args = parser.parse_args(argv)
    if args.family is not None:
        return family_main(args)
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
              "cube_height": args.cube_height or 0.04, "platform_margin": args.margin, "pick_slide": args.slide,
              "policies": {}}
    started = time.perf_counter()
    for height in args.heights:
        config = SimConfig(task="transfer_cube", cameras=("top",), image_size=(48, 64), point_cloud_cameras=(),
                           variant=variant_for(height, args.margin, args.slide))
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
