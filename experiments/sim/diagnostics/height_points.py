"""What the point branch sees of the height scene: points on the cube and the platform, and whether frozen
encoder features tell two platform heights apart.

    MUJOCO_GL=egl python experiments/sim/diagnostics/height_points.py OUTPUT_DIR \
        [--pointvla-export experiments/sim/export_pointvla] [--seeds 20] [--probe-seeds 30] \
        [--num-points 256 1024] [--depth-size 120 160 --depth-size 240 320] [--probe-heights 0.02 0.08]

The top camera's depth becomes a cloud as the simulator makes it (`pointvla_jax.sim.camera.world_points`, the
workspace crop and the sampling of `preprocess_point_cloud`), in every combination of: with or without the
arms' own points (segmentation, as `SimConfig(robot_filter="segmentation")`), uniform or farthest-point sampling, each
--num-points, each --depth-size.

1. Point counts, at reset of TransferCube's height_range scene on --seeds seeds from --first-seed (platform
   heights uniform in --height-range, drawn from each seed; no demo of the shipped exports used these seeds):
   per cloud, how many sampled points lie within 3 cm of the cube (the distance to its box, 0 on it), on it
   (within 2 mm), on the platform (within 2 mm of its box, not on the cube), and how many distinct points the
   cloud has (a robot-free cloud at reset holds fewer points than asked: `preprocess_point_cloud` pads it by
   repeats, which a max-pooled encoder ignores).
2. A linear probe: --probe-seeds other seeds (from --first-seed + 100000), each scene at both --probe-heights
   (the same x, y: only the height differs); ridge least squares from frozen features to +-1, fitted on the
   first two thirds of the seeds (both heights) and scored on the rest. The features: the 64-d max-pooled
   scene embedding of `MultiStagePointEncoder` at the sim configs' sizes, randomly initialised (3 init seeds)
   and, with --pointvla-export, the shipped PointVLA's trained one (trained on clouds with the arms, uniform
   sampling, the training height only); for scale, one hand-made feature: the cloud's highest point below
   0.3 m.

Writes OUTPUT_DIR/height_points.json and OUTPUT_DIR/height_points.png. Deterministic: the seeds give the
scenes, the sampling seed is the episode seed, the init seeds are fixed.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

NEAR_CUBE = 0.03  # metres: "within 3 cm of the cube"
ON_CUBE = 0.002  # metres: a point on the cube's surface
PROBE_RIDGE = 1e-3  # ridge strength, relative to the mean feature variance (the features are standardised)
PROBE_INIT_SEEDS = (0, 1, 2)


def distance_to_box(points: np.ndarray, centre: np.ndarray, half_size: np.ndarray) -> np.ndarray:
    """(N,) distance of (N, 3) points to an axis-aligned box (0 inside or on it)."""
    return np.linalg.norm(np.maximum(np.abs(points - centre) - half_size, 0.0), axis=1)


def record_clouds(seeds, depth_sizes, num_points_list, height_range, heights=None) -> dict:
    """Resets the height_range scene on each seed and returns its clouds, the cube, the platform and its height.

    Args:
      heights: None (each seed draws its height from `height_range`) or (S,) metres, one per seed (the same
        scene at a chosen height: `AlohaSimEnv.reset(platform_height=...)`).
    Returns {"heights": (S,), "cube": (S, 3), "cube_half": (3,), "platform": (S, 3), "platform_half": (S, 3),
    "clouds": {(depth_size, robot, sampling, num_points): {"points": (S, P, 3) float32, "mask": (S, P) bool}}}.
    """
    from pointvla_jax.core.points import preprocess_point_cloud
    from pointvla_jax.sim import camera, scenes
    from pointvla_jax.sim.config import SimConfig, Variant
    from pointvla_jax.sim.env import AlohaSimEnv

    config = SimConfig(task="transfer_cube", cameras=("top",), image_size=(48, 64), point_cloud_cameras=(),
                       variant=Variant("height_range", platform_height_range=tuple(height_range)))
    env = AlohaSimEnv(config)
    robot = scenes.robot_geoms(env.physics)
    model = env.physics.model
    box_geom = model.name2id("red_box", "geom")
    platform = model.name2id(scenes.platform_geom(env.task.objects[0]), "geom")
    cube_half = np.asarray(model.geom_size[box_geom], np.float64)
    out = {"heights": [], "cube": [], "platform": [], "platform_half": [], "clouds": {}}
    for i, seed in enumerate(seeds):
        env.reset(int(seed), observe=False, platform_height=None if heights is None else float(heights[i]))
        out["heights"].append(env.platform_height)
        out["cube"].append(np.asarray(env.physics.data.geom_xpos[box_geom], np.float64).copy())
        out["platform"].append(np.asarray(env.physics.data.geom_xpos[platform], np.float64).copy())
        # A switched-off platform (height 0) has no points: give it an empty box far away.
        out["platform_half"].append(np.asarray(model.geom_size[platform], np.float64).copy()
                                    if env.platform_height > 0 else np.full(3, -1.0))
        for size in depth_sizes:
            for robot_kind, exclude in (("with_robot", ()), ("robot_free", robot)):
                raw = camera.world_points(env.physics, ["top"], size, exclude_geoms=exclude)
                for sampling in ("uniform", "farthest"):
                    for num_points in num_points_list:
                        points, mask = preprocess_point_cloud(raw, config.crop_low, config.crop_high, num_points,
                                                              3, sampling, seed=(int(seed), 0))
                        entry = out["clouds"].setdefault((tuple(size), robot_kind, sampling, num_points),
                                                         {"points": [], "mask": []})
                        entry["points"].append(points)
                        entry["mask"].append(mask)
    for entry in out["clouds"].values():
        for key in entry:
            entry[key] = np.asarray(entry[key])
    for key in ("heights", "cube", "platform", "platform_half"):
        out[key] = np.asarray(out[key])
    out["cube_half"] = cube_half
    return out


def point_counts(points, mask, recorded) -> dict:
    """Per cloud: sampled points within NEAR_CUBE of the cube (all, and distinct ones: the mask's), on it, on the
    platform (within ON_CUBE of its box, not on the cube), and the cloud's distinct points."""
    counts = {"near_cube": [], "distinct_near_cube": [], "on_cube": [], "on_platform": [], "distinct_points": []}
    for i, (cloud, valid) in enumerate(zip(points, mask)):
        to_cube = distance_to_box(cloud, recorded["cube"][i], recorded["cube_half"])
        half = recorded["platform_half"][i]
        on_platform = (np.zeros(len(cloud), bool) if half[0] < 0 else
                       (distance_to_box(cloud, recorded["platform"][i], half) <= ON_CUBE) & (to_cube > ON_CUBE))
        counts["near_cube"].append(int((to_cube <= NEAR_CUBE).sum()))
        counts["distinct_near_cube"].append(int((valid & (to_cube <= NEAR_CUBE)).sum()))
        counts["on_cube"].append(int((to_cube <= ON_CUBE).sum()))
        counts["on_platform"].append(int(on_platform.sum()))
        counts["distinct_points"].append(int(valid.sum()))
    return counts


def make_encoder(hidden_dim: int = 64, out_dim: int = 64, stages: int = 4):
    """The point encoder at the sim configs' sizes and one jitted apply (compiled once per cloud shape)."""
    import jax

    from pointvla_jax.models.point_encoder import MultiStagePointEncoder

    encoder = MultiStagePointEncoder(hidden_dim, out_dim, stages)
    return encoder, jax.jit(lambda params, points, mask: encoder.apply({"params": params}, points, mask))


def encoder_features(encoder, apply, points, mask, params=None, init_seed: int = 0) -> np.ndarray:
    """(S, out_dim) scene embeddings of (S, P, 3) clouds (mask (S, P)) by `encoder`: `params` or a random init."""
    import jax

    if params is None:
        params = encoder.init(jax.random.PRNGKey(init_seed), points[:1], mask[:1])["params"]
    return np.concatenate([np.asarray(apply(params, points[i:i + 64], mask[i:i + 64]))
                           for i in range(0, len(points), 64)])


def two_height_probe(features: np.ndarray, high: np.ndarray, train: np.ndarray) -> dict:
    """Ridge least squares from standardised features to +-1 (`high` bool (S,): the higher platform), fitted on
    `train` (bool (S,)) and scored on the rest: held-out accuracy (0.5 is chance) and the margin between the two
    heights' mean predictions in units of their pooled standard deviation (d')."""
    test = ~train
    mean, std = features[train].mean(0), features[train].std(0)
    std = np.where(std > 1e-12, std, 1.0)  # constant features carry nothing; keep them at 0
    x = np.concatenate([(features - mean) / std, np.ones((len(features), 1))], axis=1)
    target = np.where(high, 1.0, -1.0)
    penalty = PROBE_RIDGE * int(train.sum()) * np.eye(x.shape[1])
    penalty[-1, -1] = 0.0  # the intercept is not shrunk
    weights = np.linalg.solve(x[train].T @ x[train] + penalty, x[train].T @ target[train])
    predicted = x @ weights
    correct = np.sign(predicted) == target
    a, b = predicted[test & high], predicted[test & ~high]
    spread = np.sqrt((a.var() + b.var()) / 2)
    return {"accuracy_test": float(correct[test].mean()), "accuracy_train": float(correct[train].mean()),
            "d_prime_test": float((a.mean() - b.mean()) / spread) if spread > 0 else float("inf"),
            "distinct_features": int((features[train].std(0) > 1e-12).sum())}


def highest_point(points, mask, below: float = 0.3) -> np.ndarray:
    """(S, 1) the highest valid point's z below `below` metres (the cube's top when the arms are gone)."""
    z = np.where(mask & (points[..., 2] < below), points[..., 2], -np.inf)
    return np.max(z, axis=1, keepdims=True)


def trained_encoder_params(export: str):
    """The point encoder's parameters of a PointVLA export (None when it has no point branch)."""
    from pointvla_jax.policy import load_pointvla

    _, params = load_pointvla(os.path.join(export))
    injector = params.get("expert", {}).get("injector")
    return None if injector is None else injector["point_encoder"]


def plot(result: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, (left, right) = plt.subplots(1, 2, figsize=(14, 5.5))
    names = list(result["clouds"])
    positions = np.arange(len(names))
    for offset, key, label in ((-0.27, "mean_near_cube", "within 3 cm of the cube"),
                               (0.0, "mean_on_platform", "on the platform"),
                               (0.27, "mean_distinct_points", "distinct points (rest: repeats)")):
        left.bar(positions + offset, [max(result["clouds"][n][key], 0.5) for n in names], 0.27, label=label)
    left.set_xticks(positions, [n.replace("/", "\n") for n in names], fontsize=6)
    left.set_ylabel("sampled points per cloud (mean over seeds; log)")
    left.set_yscale("log")
    left.legend(fontsize=8)
    left.set_title(f"what the point branch sees at reset ({result['count_seeds']} seeds, 0-100 mm)")
    probes = result["probes"]
    labels = list(probes)
    right.barh(np.arange(len(labels)), [probes[k]["accuracy_test"] for k in labels])
    right.axvline(0.5, color="k", lw=0.8, ls="--")
    right.set_yticks(np.arange(len(labels)), labels, fontsize=5)
    right.set_xlabel("held-out accuracy, 20 vs 80 mm (0.5: chance)")
    right.set_xlim(0.0, 1.0)
    right.set_title("linear probe on frozen features")
    figure.tight_layout()
    figure.savefig(path, dpi=110)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("output_dir")
    parser.add_argument("--pointvla-export", default="", help="a PointVLA export whose trained encoder is probed too")
    parser.add_argument("--seeds", type=int, default=20, help="seeds of the point counts (heights drawn per seed)")
    parser.add_argument("--probe-seeds", type=int, default=30, help="seeds of the probe, each at both heights")
    parser.add_argument("--first-seed", type=int, default=4_400_000)
    parser.add_argument("--num-points", nargs="+", type=int, default=[256, 1024])
    parser.add_argument("--depth-size", nargs=2, type=int, action="append", metavar=("H", "W"),
                        help="depth render size (repeatable); default 120 160 (make_demos' default) and 240 320")
    parser.add_argument("--height-range", nargs=2, type=float, default=(0.0, 0.1), metavar=("LOW", "HIGH"))
    parser.add_argument("--probe-heights", nargs=2, type=float, default=(0.02, 0.08), metavar=("LOW", "HIGH"))
    args = parser.parse_args(argv)
    if args.seeds < 1 or args.probe_seeds < 3 or not 0 <= args.probe_heights[0] < args.probe_heights[1]:
        raise SystemExit("need --seeds >= 1, --probe-seeds >= 3 and 0 <= LOW < HIGH --probe-heights (metres)")
    depth_sizes = [tuple(s) for s in args.depth_size] if args.depth_size else [(120, 160), (240, 320)]
    os.makedirs(args.output_dir, exist_ok=True)
    started = time.perf_counter()
    seeds = np.arange(args.first_seed, args.first_seed + args.seeds)
    counted = record_clouds(seeds, depth_sizes, args.num_points, args.height_range)
    # The probe's scenes: other seeds, each at both heights (the same x, y: only the height tells them apart).
    probe_seeds = np.arange(args.first_seed + 100_000, args.first_seed + 100_000 + args.probe_seeds)
    low, high = args.probe_heights
    probed = record_clouds(np.concatenate([probe_seeds, probe_seeds]), depth_sizes, args.num_points,
                           (0.0, max(high, args.height_range[1])),
                           heights=[low] * len(probe_seeds) + [high] * len(probe_seeds))
    is_high = np.arange(2 * len(probe_seeds)) >= len(probe_seeds)
    train = np.tile(np.arange(len(probe_seeds)) < (2 * len(probe_seeds)) // 3, 2)
    trained = trained_encoder_params(args.pointvla_export) if args.pointvla_export else None
    encoder, apply = make_encoder()

    result = {"count_seeds": int(len(seeds)), "count_seed_range": [int(seeds[0]), int(seeds[-1])],
              "height_range": list(args.height_range), "probe_heights_mm": [low * 1000, high * 1000],
              "probe_seed_range": [int(probe_seeds[0]), int(probe_seeds[-1])],
              "probe_train_seeds": int(train[:len(probe_seeds)].sum()),
              "probe_test_seeds": int((~train[:len(probe_seeds)]).sum()), "probe_ridge": PROBE_RIDGE,
              "pointvla_export": args.pointvla_export, "clouds": {}, "probes": {}}
    for key, cloud in counted["clouds"].items():
        size, robot_kind, sampling, num_points = key
        name = f"depth {size[0]}x{size[1]}/{robot_kind}/{sampling}/{num_points}"
        counts = point_counts(cloud["points"], cloud["mask"], counted)
        result["clouds"][name] = {**{f"mean_{k}": float(np.mean(v)) for k, v in counts.items()},
                                  "min_near_cube": int(np.min(counts["near_cube"])), **counts}
        probe_cloud = probed["clouds"][key]
        points, mask = probe_cloud["points"], probe_cloud["mask"]
        feature_sets = {"highest point below 0.3 m": highest_point(points, mask)}
        for init_seed in PROBE_INIT_SEEDS:
            feature_sets[f"random encoder (init {init_seed})"] = encoder_features(encoder, apply, points, mask,
                                                                                  init_seed=init_seed)
        if trained is not None:
            feature_sets["trained encoder (export)"] = encoder_features(encoder, apply, points, mask, trained)
        for feature_name, features in feature_sets.items():
            result["probes"][f"{name}: {feature_name}"] = two_height_probe(features, is_high, train)
    result["count_heights_mm"] = (counted["heights"] * 1000).round(3).tolist()
    result["seconds"] = round(time.perf_counter() - started, 1)
    with open(os.path.join(args.output_dir, "height_points.json"), "w") as f:
        json.dump(result, f, indent=1)
    plot(result, os.path.join(args.output_dir, "height_points.png"))
    for name, cloud in result["clouds"].items():
        print(f"{name}: within 3 cm of the cube {cloud['mean_near_cube']:.1f} (min {cloud['min_near_cube']}; "
              f"distinct {cloud['mean_distinct_near_cube']:.1f}), on it {cloud['mean_on_cube']:.1f}, "
              f"on the platform {cloud['mean_on_platform']:.1f}, distinct {cloud['mean_distinct_points']:.0f}")
    for name, probe in result["probes"].items():
        print(f"{name}: held-out accuracy {probe['accuracy_test']:.2f} (train {probe['accuracy_train']:.2f}, "
              f"d' {probe['d_prime_test']:.1f})")


if __name__ == "__main__":
    main()
