"""Looks inside an RLDS dataset: counts, feature shapes, statistics, and a PNG of one sample.

  python -m pointvla_jax.data.inspect DIR [--episode 0] [--step 0] [--chunk-size 50] [--output PNG]

DIR is a dataset folder NAME/VERSION (as written by the writer or the
conversion CLI). The PNG (default `inspect_<NAME>.png` in the current folder)
shows the sample's camera images, a top-down (x-y) and a side (x-z) view of its
point cloud, and the action chunk that starts at the step.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from pointvla_jax.core.tensorflow_env import quiet_tensorflow
from pointvla_jax.data.features import IMAGE_PREFIX, spec_from_info
from pointvla_jax.data.normalization import compute_statistics
from pointvla_jax.data.paths import open_dataset
from pointvla_jax.data.text import as_text


def describe(builder) -> str:
    """Counts, feature shapes and state/action statistics of a dataset, as text."""
    spec = spec_from_info(builder.info)
    statistics = compute_statistics(builder, builder.data_dir)
    lines = [
        f"dataset {spec.name} {spec.version} at {builder.data_dir}",
        f"episodes: {statistics['num_episodes']}  steps: {statistics['num_steps']}",
        f"cameras: {', '.join(spec.cameras)}  image: {spec.image_size[0]}x{spec.image_size[1]} {spec.image_encoding}",
        f"point cloud: {'none (2D only)' if not spec.point_dim else f'(N, {spec.point_dim})'}",
        "features:",
        *(f"  {line}" for line in str(builder.info.features).splitlines()),
    ]
    with np.printoptions(precision=3, suppress=True, linewidth=120):
        for key in ("state", "action"):
            for stat in ("mean", "std", "min", "max"):
                lines.append(f"{key:6s} {stat:4s} {statistics[key][stat]}")
    return "\n".join(lines)


def load_steps(builder, episode: int) -> list[dict]:
    """One episode's steps, decoded, as numpy dicts."""
    num_episodes = builder.info.splits["train"].num_examples
    if not 0 <= episode < num_episodes:
        raise ValueError(f"--episode {episode}: the dataset has episodes 0..{num_episodes - 1}")
    dataset = builder.as_dataset(split=f"train[{episode}:{episode + 1}]")
    return list(next(iter(dataset))["steps"].as_numpy_iterator())


def point_summary(steps: list[dict]) -> str:
    """Points per step and the xyz bounds over an episode: what the crop box should cover."""
    clouds = [s["observation"]["point_cloud"] for s in steps]
    counts = [len(c) for c in clouds]
    xyz = np.concatenate([c[:, :3] for c in clouds])
    with np.printoptions(precision=3, suppress=True):
        return (
            f"points per step: min {min(counts)} mean {np.mean(counts):.0f} max {max(counts)}; "
            f"xyz min {xyz.min(0)} max {xyz.max(0)}"
        )


def plot_sample(steps: list[dict], step: int, cameras, chunk_size: int, path: str) -> None:
    """Writes the PNG: camera images, two views of the point cloud, the action chunk."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    observation = steps[step]["observation"]
    cloud = observation.get("point_cloud")
    panels = len(cameras) + (2 if cloud is not None else 0) + 1
    figure, axes = plt.subplots(1, panels, figsize=(3.2 * panels, 3.4))
    for axis, cam in zip(axes, cameras):
        axis.imshow(observation[f"{IMAGE_PREFIX}{cam}"])
        axis.set_title(cam)
        axis.axis("off")
    index = len(cameras)
    if cloud is not None:
        colours = cloud[:, 3:6] if cloud.shape[1] == 6 else cloud[:, 2]
        for axis, (a, b, title) in zip(axes[index:], ((0, 1, "top (x-y)"), (0, 2, "side (x-z)"))):
            axis.scatter(cloud[:, a], cloud[:, b], c=colours, s=2)
            axis.set_title(f"{title}, {len(cloud)} pts")
            axis.set_aspect("equal", adjustable="datalim")
        index += 2
    chunk = np.stack([s["action"] for s in steps[step : step + chunk_size]])
    axes[index].plot(chunk)
    axes[index].set_title(f"action chunk ({len(chunk)}/{chunk_size} steps)")
    axes[index].set_xlabel("step in chunk")
    instruction = as_text(steps[step]["language_instruction"])
    figure.suptitle(f"step {step}: {instruction}", fontsize=9)
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("dir", help="dataset folder NAME/VERSION")
    parser.add_argument("--episode", type=int, default=0)
    parser.add_argument("--step", type=int, default=0)
    parser.add_argument("--chunk-size", type=int, default=50)
    parser.add_argument("--output", default=None, help="PNG path (default: ./inspect_<NAME>.png)")
    args = parser.parse_args(argv)
    quiet_tensorflow()
    try:
        builder = open_dataset(args.dir, "DIR")
        description = describe(builder)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(description)
    steps = load_steps(builder, args.episode)
    if not 0 <= args.step < len(steps):
        raise ValueError(f"--step {args.step}: episode {args.episode} has steps 0..{len(steps) - 1}")
    spec = spec_from_info(builder.info)
    if spec.has_point_cloud:
        print(f"episode {args.episode}: {point_summary(steps)}")
    output = args.output or f"inspect_{spec.name}.png"
    plot_sample(steps, args.step, spec.cameras, args.chunk_size, output)
    print(f"wrote {output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
