"""Looks inside an RLDS dataset: counts, feature shapes, statistics, and a PNG of one sample.

  python -m pointvla_jax.data.inspect DIR [--episode 0] [--step 0] [--chunk-size 50] [--output PNG]
      [--crop-low X Y Z --crop-high X Y Z]

DIR is a dataset folder NAME/VERSION (as written by the writer or the
conversion CLI). The PNG (default `inspect_<NAME>.png` in the current folder)
shows the sample's camera images, a top-down (x-y) and a side (x-z) view of its
point cloud coloured by height (z, metres, with a colorbar), and the action
chunk that starts at the step. Both cloud views draw the workspace crop box:
the one of the dataset's depth_pipeline.json (a conversion with --calibration
writes it), or the --crop-low/--crop-high pair (which takes its place when
given); with neither, no box.
"""

from __future__ import annotations

import argparse
import json
import math
import os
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


def crop_box(dataset_dir: str, crop_low=None, crop_high=None) -> tuple[tuple, tuple, str] | None:
    """The workspace box to draw: (low (3,), high (3,), where it came from), or None.

    --crop-low/--crop-high when given (both), else the crop box of DATASET_DIR/depth_pipeline.json (the
    depth pipeline a conversion with --calibration recorded), else None.

    Raises:
      ValueError: only one of the flags, a box with low >= high, or a depth_pipeline.json without a crop box.
    """
    from pointvla_jax.data.conversion import DEPTH_PIPELINE_FILE

    if (crop_low is None) != (crop_high is None):
        raise ValueError("--crop-low and --crop-high: give both corners of the box (or neither)")
    if crop_low is not None:
        low, high, where = crop_low, crop_high, "--crop-low/--crop-high"
    else:
        path = os.path.join(dataset_dir, DEPTH_PIPELINE_FILE)
        if not os.path.isfile(path):
            return None
        try:
            with open(path) as handle:
                record = json.load(handle)
            low, high = record["crop_low"], record["crop_high"]
        except (OSError, ValueError, KeyError, TypeError) as error:
            raise ValueError(f"{path}: no crop box ({type(error).__name__}: {error})") from None
        where = path
    try:
        low, high = tuple(float(v) for v in low), tuple(float(v) for v in high)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: the crop box's corners must be 3 numbers each, got {low!r} and {high!r}") from None
    if len(low) != 3 or len(high) != 3 or not all(math.isfinite(v) for v in low + high) \
            or any(lo >= hi for lo, hi in zip(low, high)):
        raise ValueError(f"{where}: the crop box needs 3 finite numbers per corner with low < high, got "
                         f"{list(low)} and {list(high)}")
    return low, high, where


def plot_sample(steps: list[dict], step: int, cameras, chunk_size: int, path: str, box=None) -> None:
    """Writes the PNG: camera images, two views of the point cloud coloured by height, the action chunk.

    Args:
      box: (low (3,), high (3,)) the workspace crop box drawn on both cloud views, or None.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    observation = steps[step]["observation"]
    cloud = observation.get("point_cloud")
    panels = len(cameras) + (2 if cloud is not None else 0) + 1
    figure, axes = plt.subplots(1, panels, figsize=(3.2 * panels + (0.6 if cloud is not None else 0), 3.4))
    for axis, cam in zip(axes, cameras):
        axis.imshow(observation[f"{IMAGE_PREFIX}{cam}"])
        axis.set_title(cam)
        axis.axis("off")
    index = len(cameras)
    if cloud is not None:
        height = cloud[:, 2]
        outside = 0
        if box is not None:
            low, high = np.asarray(box[0]), np.asarray(box[1])
            outside = int(np.count_nonzero(np.any((cloud[:, :3] < low) | (cloud[:, :3] > high), axis=1)))
        scatter = None
        for axis, (a, b, title) in zip(axes[index:], ((0, 1, "top (x-y)"), (0, 2, "side (x-z)"))):
            scatter = axis.scatter(cloud[:, a], cloud[:, b], c=height, cmap="viridis", s=2)
            if box is not None:
                axis.add_patch(Rectangle((box[0][a], box[0][b]), box[1][a] - box[0][a], box[1][b] - box[0][b],
                                         fill=False, edgecolor="red", linestyle="--", linewidth=1.2,
                                         label="crop box"))
            axis.set_xlabel("xyz"[a] + " (m)")
            axis.set_ylabel("xyz"[b] + " (m)")
            axis.set_title(f"{title}, {len(cloud)} pts" + (f", {outside} outside the box" if outside else ""),
                           fontsize=9)
            axis.set_aspect("equal", adjustable="datalim")
        figure.colorbar(scatter, ax=axes[index + 1], label="height z (m)", fraction=0.08, pad=0.04)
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
    parser.add_argument("--crop-low", nargs=3, type=float, default=None, metavar=("X", "Y", "Z"),
                        help="a workspace box to draw on the cloud views (default: depth_pipeline.json's, if any)")
    parser.add_argument("--crop-high", nargs=3, type=float, default=None, metavar=("X", "Y", "Z"))
    args = parser.parse_args(argv)
    quiet_tensorflow()
    try:  # a missing folder, an episode or step out of range: one line (exit 2), no traceback
        builder = open_dataset(args.dir, "DIR")
        box = crop_box(builder.data_dir, args.crop_low, args.crop_high)
        description = describe(builder)
        print(description)
        steps = load_steps(builder, args.episode)
        if not 0 <= args.step < len(steps):
            raise ValueError(f"--step {args.step}: episode {args.episode} has steps 0..{len(steps) - 1}")
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    spec = spec_from_info(builder.info)
    if spec.has_point_cloud:
        print(f"episode {args.episode}: {point_summary(steps)}")
        if box is not None:
            with np.printoptions(precision=3, suppress=True):
                print(f"crop box: low {np.array(box[0])} high {np.array(box[1])} (from {box[2]})")
    output = args.output or f"inspect_{spec.name}.png"
    plot_sample(steps, args.step, spec.cameras, args.chunk_size, output, box=None if box is None else box[:2])
    print(f"wrote {output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
