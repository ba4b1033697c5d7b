"""What the point branch sees of the height scene: points near the cube, and whether frozen encoder features
tell the platform height.

    MUJOCO_GL=egl python experiments/sim/diagnostics/height_points.py OUTPUT_DIR \
        [--pointvla-export experiments/sim/export_pointvla] [--seeds 300] [--first-seed 4400000]

At reset of TransferCube's height_range scene (platform heights uniform in [0, 100) mm, drawn from each seed,
the seeds from --first-seed on; no demo of the shipped exports used them), the top camera's depth becomes a
cloud as the simulator makes it (`pointvla_jax.sim.camera.world_points`, the workspace crop and the sampling
of `preprocess_point_cloud`), in four ways: with or without the arms' own points (segmentation,
`SimConfig.remove_robot_points`) and uniform or farthest-point sampling to --num-points, at each --depth-size.

1. Near the cube: per cloud, how many of the sampled points lie within 3 cm of the cube (the distance to its
   axis-aligned box, so points on it count as 0; the platform's top edge below it counts too), how many lie
   on it (within 2 mm), and how many distinct points the cloud has (a robot-free cloud at reset holds fewer
   points than asked: `preprocess_point_cloud` pads it by repeats, which a max-pooled encoder ignores).
2. A linear probe: ridge least squares from frozen point-encoder features (the 64-d max-pooled scene
   embedding of `MultiStagePointEncoder` at the sim configs' sizes) to the platform height, fitted on the
   first two thirds of the seeds and scored on the rest (held-out R², mean absolute error in mm). The
   encoder is randomly initialised (3 init seeds) and, with --pointvla-export, the shipped PointVLA's trained
   one (trained on clouds with the arms, uniform sampling, the training height only). For scale, the same
   probe on one hand-made feature: the cloud's highest point below 0.3 m.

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


def record_clouds(seeds, depth_sizes, num_points: int, height_range) -> dict:
    """Resets the height_range scene on each seed and returns its clouds, the cube and the platform height.

    Returns {"heights": (S,), "cube": (S, 3), "cube_half": (3,), "clouds": {(depth_size, robot, sampling):
    {"points": (S, P, 3) float32, "mask": (S, P) bool, "raw_count": (S,)}}}.
    """
    from pointvla_jax.core.points import preprocess_point_cloud
    from pointvla_jax.sim import camera, scenes
    from pointvla_jax.sim.config import SimConfig, Variant
    from pointvla_jax.sim.env import AlohaSimEnv

    config = SimConfig(task="transfer_cube", cameras=("top",), image_size=(48, 64), point_cloud_cameras=(),
                       variant=Variant("height_range", platform_height_range=tuple(height_range)))
    env = AlohaSimEnv(config)
    robot = scenes.robot_geoms(env.physics)
    box_geom = env.physics.model.name2id("red_box", "geom")
    cube_half = np.asarray(env.physics.model.geom_size[box_geom], np.float64)
    heights, cubes, clouds = [], [], {}
    for seed in seeds:
        env.reset(int(seed), observe=False)
        heights.append(env.platform_height)
        cubes.append(np.asarray(env.physics.data.geom_xpos[box_geom], np.float64).copy())
        for size in depth_sizes:
            for robot_kind, exclude in (("with_robot", ()), ("robot_free", robot)):
                raw = camera.world_points(env.physics, ["top"], size, exclude_geoms=exclude)
                for sampling in ("uniform", "farthest"):
                    points, mask = preprocess_point_cloud(raw, config.crop_low, config.crop_high, num_points, 3,
                                                          sampling, seed=(int(seed), 0))
                    entry = clouds.setdefault((tuple(size), robot_kind, sampling),
                                              {"points": [], "mask": [], "raw_count": []})
                    entry["points"].append(points)
                    entry["mask"].append(mask)
                    entry["raw_count"].append(int(mask.sum()))
    for entry in clouds.values():
        for key in entry:
            entry[key] = np.asarray(entry[key])
    return {"heights": np.asarray(heights), "cube": np.asarray(cubes), "cube_half": cube_half, "clouds": clouds}


def near_cube_counts(points, mask, cubes, cube_half) -> dict:
    """Per cloud: sampled points within NEAR_CUBE of the cube (all, and distinct ones: the mask's), on it, and
    the cloud's distinct points."""
    near, distinct_near, on, distinct = [], [], [], []
    for cloud, valid, centre in zip(points, mask, cubes):
        distance = distance_to_box(cloud, centre, cube_half)
        near.append(int((distance <= NEAR_CUBE).sum()))
        distinct_near.append(int((valid & (distance <= NEAR_CUBE)).sum()))
        on.append(int((distance <= ON_CUBE).sum()))
        distinct.append(int(valid.sum()))
    return {"near_cube": near, "distinct_near_cube": distinct_near, "on_cube": on, "distinct_points": distinct}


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


def ridge_probe(features: np.ndarray, target: np.ndarray, train: np.ndarray) -> dict:
    """Ridge least squares on standardised features, fitted on `train` (bool (S,)) and scored on the rest."""
    test = ~train
    mean, std = features[train].mean(0), features[train].std(0)
    std = np.where(std > 1e-12, std, 1.0)  # constant features carry nothing; keep them at 0
    x = (features - mean) / std
    x = np.concatenate([x, np.ones((len(x), 1))], axis=1)
    penalty = PROBE_RIDGE * len(x[train]) * np.eye(x.shape[1])
    penalty[-1, -1] = 0.0  # the intercept is not shrunk
    weights = np.linalg.solve(x[train].T @ x[train] + penalty, x[train].T @ target[train])
    predicted = x @ weights
    residual = target[test] - predicted[test]
    r2 = 1.0 - float((residual ** 2).sum() / ((target[test] - target[test].mean()) ** 2).sum())
    return {"r2_test": r2, "mae_mm_test": float(np.abs(residual).mean() * 1000),
            "r2_train": 1.0 - float(((target[train] - predicted[train]) ** 2).sum()
                                    / ((target[train] - target[train].mean()) ** 2).sum())}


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

    figure, (left, right) = plt.subplots(1, 2, figsize=(12, 4.5))
    names = list(result["clouds"])
    near = [np.mean(result["clouds"][n]["near_cube"]) for n in names]
    distinct = [np.mean(result["clouds"][n]["distinct_points"]) for n in names]
    positions = np.arange(len(names))
    left.bar(positions - 0.2, near, 0.4, label="within 3 cm of the cube")
    left.bar(positions + 0.2, distinct, 0.4, label="distinct points (rest: repeats)")
    left.set_xticks(positions, [n.replace("/", "\n") for n in names], fontsize=7)
    left.set_ylabel(f"of {result['num_points']} sampled points (mean over seeds)")
    left.set_yscale("log")
    left.legend(fontsize=8)
    left.set_title("what the point branch sees at reset")
    probes = result["probes"]
    labels = list(probes)
    right.barh(np.arange(len(labels)), [max(probes[k]["r2_test"], -0.2) for k in labels])
    right.set_yticks(np.arange(len(labels)), labels, fontsize=7)
    right.set_xlabel("held-out R² of platform height (clipped at -0.2)")
    right.set_xlim(-0.2, 1.0)
    right.set_title("linear probe on frozen features")
    figure.tight_layout()
    figure.savefig(path, dpi=110)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("output_dir")
    parser.add_argument("--pointvla-export", default="", help="a PointVLA export whose trained encoder is probed too")
    parser.add_argument("--seeds", type=int, default=300)
    parser.add_argument("--first-seed", type=int, default=4_400_000)
    parser.add_argument("--num-points", type=int, default=1024)
    parser.add_argument("--depth-size", nargs=2, type=int, action="append", metavar=("H", "W"),
                        help="depth render size (repeatable); default 120 160 (make_demos' default) and 240 320")
    parser.add_argument("--height-range", nargs=2, type=float, default=(0.0, 0.1), metavar=("LOW", "HIGH"))
    args = parser.parse_args(argv)
    depth_sizes = [tuple(s) for s in args.depth_size] if args.depth_size else [(120, 160), (240, 320)]
    os.makedirs(args.output_dir, exist_ok=True)
    seeds = np.arange(args.first_seed, args.first_seed + args.seeds)
    started = time.perf_counter()
    recorded = record_clouds(seeds, depth_sizes, args.num_points, args.height_range)
    heights = recorded["heights"]
    train = np.arange(len(seeds)) < (2 * len(seeds)) // 3
    trained = trained_encoder_params(args.pointvla_export) if args.pointvla_export else None
    encoder, apply = make_encoder()

    result = {"seeds": [int(seeds[0]), int(seeds[-1])], "num_points": args.num_points,
              "height_range": list(args.height_range), "probe_train_seeds": int(train.sum()),
              "probe_test_seeds": int((~train).sum()), "probe_ridge": PROBE_RIDGE,
              "pointvla_export": args.pointvla_export, "clouds": {}, "probes": {}}
    for (size, robot_kind, sampling), cloud in recorded["clouds"].items():
        name = f"depth {size[0]}x{size[1]}/{robot_kind}/{sampling}"
        counts = near_cube_counts(cloud["points"], cloud["mask"], recorded["cube"], recorded["cube_half"])
        result["clouds"][name] = {**counts, **{f"mean_{k}": float(np.mean(v)) for k, v in counts.items()},
                                  "min_near_cube": int(np.min(counts["near_cube"]))}
        feature_sets = {"highest point below 0.3 m": highest_point(cloud["points"], cloud["mask"])}
        for init_seed in PROBE_INIT_SEEDS:
            feature_sets[f"random encoder (init {init_seed})"] = encoder_features(encoder, apply, cloud["points"],
                                                                                  cloud["mask"], init_seed=init_seed)
        if trained is not None:
            feature_sets["trained encoder (export)"] = encoder_features(encoder, apply, cloud["points"],
                                                                           cloud["mask"], trained)
        for feature_name, features in feature_sets.items():
            result["probes"][f"{name}: {feature_name}"] = ridge_probe(features, heights, train)
    result["heights_mm"] = (heights * 1000).round(3).tolist()
    result["seconds"] = round(time.perf_counter() - started, 1)
    with open(os.path.join(args.output_dir, "height_points.json"), "w") as f:
        json.dump(result, f, indent=1)
    plot(result, os.path.join(args.output_dir, "height_points.png"))
    for name, cloud in result["clouds"].items():
        print(f"{name}: within 3 cm of the cube {cloud['mean_near_cube']:.1f} (min {cloud['min_near_cube']}; "
              f"distinct {cloud['mean_distinct_near_cube']:.1f}), "
              f"on it {cloud['mean_on_cube']:.1f}, distinct {cloud['mean_distinct_points']:.0f} "
              f"of {args.num_points}")
    for name, probe in result["probes"].items():
        print(f"{name}: held-out R² {probe['r2_test']:.3f}, MAE {probe['mae_mm_test']:.1f} mm "
              f"(train R² {probe['r2_train']:.3f})")


if __name__ == "__main__":
    main()
