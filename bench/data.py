"""Throughput of the data pipeline: samples/s for 3 cameras at 224 px and 4096 → 1024 points.

  python bench/data.py [--episodes 8] [--steps 50] [--batch-size 8] [--batches 30] [--cores 2] [--repeats 3]

Writes a synthetic RLDS dataset to a temporary folder (smooth images with
noise, so PNGs are of a realistic size), then times `make_dataset(...,
"train")` after a warm-up for three point samplings, interleaved `--repeats`
times (on a shared machine the load moves: compare medians and ratios of the
same run): uniform, farthest-point sampling (the numba kernel), and the
baseline "farthest_numpy": the per-axis numpy loop the pipeline ran before the
kernel (same indices, holds the GIL), swapped in for this process only. Prints
the CPU, a table and writes bench/results/data.json.
"""

from __future__ import annotations

import argparse
import itertools
import os
import tempfile
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np
from machine import describe_machine, machine_line, write_result

CAMERAS = ("cam_high", "cam_left_wrist", "cam_right_wrist")
IMAGE_SIZE = (224, 224)
RAW_POINTS = 4096
POINTS = 1024


def synthetic_episode(length: int, seed: int, cameras=CAMERAS, image_size=IMAGE_SIZE, raw_points: int = RAW_POINTS,
                      **texts: str) -> dict:
    """An episode of smooth noisy images (PNGs of a realistic size), random state/action, `raw_points`
    uniform points per step (0: none) and `texts` (language_instruction, reasoning) as given."""
    rng = np.random.default_rng(seed)
    ramp = np.linspace(0, 1, image_size[0])[:, None] * np.linspace(0, 1, image_size[1])[None, :]

    def image(t, c):
        base = 255 * ramp[..., None] * rng.uniform(0.3, 1, 3) + 20 * np.sin(t + c)
        return np.clip(base + rng.normal(0, 4, base.shape), 0, 255).astype(np.uint8)

    episode = {
        "images": {cam: np.stack([image(t, c) for t in range(length)]) for c, cam in enumerate(cameras)},
        "state": rng.normal(size=(length, 14)).astype(np.float32),
        "action": rng.normal(size=(length, 14)).astype(np.float32),
        "language_instruction": "fold the shirt",
        "file_path": f"synthetic_{seed}",
        **texts,
    }
    if raw_points:
        episode["point_cloud"] = rng.uniform(-1.2, 1.2, size=(length, raw_points, 3)).astype(np.float32)
    return episode


def numpy_loop_farthest_point_indices(xyz: np.ndarray, num_points: int, rng: np.random.Generator) -> np.ndarray:
    """The baseline: farthest-point sampling as the pipeline ran it before the kernel (same draws, same indices)."""
    x, y, z = np.ascontiguousarray(np.asarray(xyz, np.float32).T)
    chosen = np.empty(num_points, dtype=np.int64)
    chosen[0] = rng.integers(x.shape[0])
    nearest = np.full(x.shape, np.inf, np.float32)
    distance, scratch = np.empty_like(nearest), np.empty_like(nearest)
    for i in range(num_points):
        if i:
            chosen[i] = nearest.argmax()
        c = chosen[i]
        np.subtract(x, x[c], out=distance)
        np.multiply(distance, distance, out=distance)
        for axis in (y, z):
            np.subtract(axis, axis[c], out=scratch)
            np.multiply(scratch, scratch, out=scratch)
            np.add(distance, scratch, out=distance)
        np.minimum(nearest, distance, out=nearest)
    return chosen


def time_farthest_alone(repeats: int = 20) -> dict:
    """ms per cloud of farthest-point sampling alone (4096 points cropped to the box, 1024 picked): kernel vs loop."""
    from pointvla_jax.core import points

    raw = np.random.default_rng(0).uniform(-1.2, 1.2, (RAW_POINTS, 3)).astype(np.float32)
    xyz = points.crop_to_box(raw, (-1.0,) * 3, (1.0,) * 3)
    variants = {"kernel": points.farthest_point_indices, "numpy_loop": numpy_loop_farthest_point_indices}
    times = {name: [] for name in variants}
    for name, sample in variants.items():  # compile / warm up, and check they agree
        times[name].append(sample(xyz, POINTS, np.random.default_rng(1)))
    np.testing.assert_array_equal(times["kernel"].pop(), times["numpy_loop"].pop())
    for _ in range(repeats):
        for name, sample in variants.items():
            start = time.perf_counter()
            sample(xyz, POINTS, np.random.default_rng(1))
            times[name].append(1e3 * (time.perf_counter() - start))
    return {name: {"median_ms": float(np.median(t)), "min_ms": float(np.min(t)), "cropped_points": len(xyz)}
            for name, t in times.items()}


def time_sampling(config, statistics, batches: int, variant: str) -> float:
    """samples/s of the pipeline with one sampling variant (see the module doc)."""
    from pointvla_jax.core import points

    kernel = points.farthest_point_indices
    config.point_cloud.sampling = "uniform" if variant == "uniform" else "farthest"
    if variant == "farthest_numpy":
        points.farthest_point_indices = numpy_loop_farthest_point_indices
    try:
        return time_pipeline(config, statistics, batches)
    finally:
        points.farthest_point_indices = kernel


def time_pipeline(config, statistics, batches: int, warmup: int = 3) -> float:
    from pointvla_jax.data import pipeline

    iterator = pipeline.numpy_batches(pipeline.make_dataset(config, "train", statistics, 0, 1))
    return samples_per_second(iterator, config.batch_size, batches, warmup)


def samples_per_second(iterator, batch_size: int, batches: int, warmup: int) -> float:
    """The rate of `batches` batches of `iterator`, after `warmup` untimed ones."""
    for _ in itertools.islice(iterator, warmup):
        pass
    start = time.perf_counter()
    for _ in itertools.islice(iterator, batches):
        pass
    return batches * batch_size / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--batches", type=int, default=30)
    parser.add_argument("--cores", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3, help="rounds of the three samplings, interleaved")
    parser.add_argument("--output", default=os.path.join(os.path.dirname(__file__), "results", "data.json"))
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, set(sorted(os.sched_getaffinity(0))[: args.cores]))
    machine = describe_machine()
    print(machine_line(machine), flush=True)

    from pointvla_jax.data import pipeline
    from pointvla_jax.data.features import DatasetSpec
    from pointvla_jax.data.writer import write_dataset

    pipeline.configure_tensorflow(args.cores)
    with tempfile.TemporaryDirectory(prefix="bench_data_") as root:
        spec = DatasetSpec("bench", CAMERAS, IMAGE_SIZE, point_dim=3)
        start = time.perf_counter()
        episodes = (synthetic_episode(args.steps, i) for i in range(args.episodes))
        path = write_dataset(episodes, root, spec)
        write_s = time.perf_counter() - start
        config = pipeline.get_data_config()
        config.datasets.main.path = path
        config.batch_size = args.batch_size
        config.val_fraction = 0.0
        config.num_parallel_calls = args.cores
        config.num_threads = args.cores
        config.point_cloud.num_points = POINTS
        statistics = pipeline.load_or_compute_statistics(config, os.path.join(root, "work"))
        print(f"{args.episodes} episodes x {args.steps} steps written in {write_s:.1f} s", flush=True)
        alone = time_farthest_alone()
        runs = {"uniform": [], "farthest": [], "farthest_numpy": []}
        for repeat in range(args.repeats):
            for sampling, rates in runs.items():
                rates.append(time_sampling(config, statistics, args.batches, sampling))
                print(f"round {repeat + 1}/{args.repeats} {sampling}: {rates[-1]:.1f} samples/s", flush=True)

    rows = [{"sampling": sampling, "samples_per_s": float(np.median(rates)), "runs": rates}
            for sampling, rates in runs.items()]
    rate = {row["sampling"]: row["samples_per_s"] for row in rows}
    ratios = {"farthest / uniform": rate["farthest"] / rate["uniform"],
              "farthest_numpy / uniform": rate["farthest_numpy"] / rate["uniform"],
              "farthest / farthest_numpy": rate["farthest"] / rate["farthest_numpy"]}
    print(machine_line(machine))
    print(f"{'cameras':>8} {'image':>8} {'points':>12} {'sampling':>14} {'batch':>6} {'samples/s':>10}  (median of "
          f"{args.repeats})")
    for row in rows:
        print(f"{len(CAMERAS):>8} {'224x224':>8} {f'{RAW_POINTS}->{POINTS}':>12} {row['sampling']:>14} "
              f"{args.batch_size:>6} {row['samples_per_s']:>10.1f}")
    for name, value in ratios.items():
        print(f"{name}: {value:.2f}")
    print(f"farthest-point sampling alone, {alone['kernel']['cropped_points']} -> {POINTS} points: kernel "
          f"{alone['kernel']['median_ms']:.2f} ms (min {alone['kernel']['min_ms']:.2f}), numpy loop "
          f"{alone['numpy_loop']['median_ms']:.2f} ms (min {alone['numpy_loop']['min_ms']:.2f}), median of 20")
    result = {
        "cameras": len(CAMERAS), "image_size": IMAGE_SIZE, "raw_points": RAW_POINTS, "points": POINTS,
        "batch_size": args.batch_size, "batches": args.batches, "cores": args.cores, "repeats": args.repeats,
        "episodes": args.episodes, "steps": args.steps, "write_s": write_s, "results": rows,
        "ratios": ratios, "farthest_alone": alone, "machine": machine,
    }
    write_result(args.output, result)


if __name__ == "__main__":
    main()
