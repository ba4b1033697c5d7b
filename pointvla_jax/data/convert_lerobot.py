"""Converts a LeRobot dataset (v3.0 or v2.1: parquet + mp4) into one RLDS dataset.

  python -m pointvla_jax.data.convert_lerobot --input LEROBOT_ROOT --output DIR --name NAME \
      [--camera observation.images.cam_high=cam_high ...] [--state observation.state] [--action action] \
      [--point_cloud observation.points] [--image_size H W] [--depth observation.images.top_depth=top ...]

LEROBOT_ROOT holds `meta/info.json` (a local copy of a LeRobot dataset). Every episode
is read with pyarrow and PyAV (`pointvla_jax.data.lerobot`: frames as LeRobot's reader
picks them), its task becomes `language_instruction`, and it is validated and written as
`convert_hdf5` does (`pointvla_jax.data.conversion`): episodes that fail are skipped and
reported, the dataset lands all or nothing in DIR/NAME/1.0.0, --strict writes nothing
when any episode is skipped. Without --camera every image/video feature is kept, named
by its last dotted part (observation.images.cam_high → cam_high); depth maps (lerobot's
`is_depth_map` features) are never cameras: --depth KEY=NAME (or --depth all) reads them into
each episode's `depth` (raw units, `pointvla_jax.data.lerobot.LeRobotReader.read_depth`) for a
depth → point-cloud step; without one they are not read. Exit status: 0 when
the dataset was written, 1 when it was not, 2 when the input is not a LeRobot dataset,
a flag names a feature it lacks, or the dataset exists (without --overwrite).
"""

from __future__ import annotations

import argparse
import functools
import sys

from pointvla_jax.data.conversion import (
    ConversionReport,
    Source,
    add_output_arguments,
    convert_sources,
    dataset_name,
    run_conversion,
)
from pointvla_jax.data.lerobot import DEFAULT_TOLERANCE_S, KeyMapping, LeRobotReader


def parse_cameras(values, flag: str = "--camera") -> tuple[tuple[str, str], ...] | None:
    """["observation.images.top=top", ...] → (("observation.images.top", "top"), ...); None when empty."""
    if not values:
        return None
    pairs = []
    for value in values:
        key, sep, camera = value.partition("=")
        if not sep or not key or not camera:
            raise ValueError(f"{flag} {value!r}: expected LEROBOT_KEY=CAMERA, "
                             "e.g. observation.images.cam_high=cam_high")
        pairs.append((key, camera))
    return tuple(pairs)


def parse_depth(values) -> tuple[tuple[str, str], ...] | str | None:
    """--depth values → ((key, camera), ...), "all" (every depth map, default names), or None when empty."""
    if list(values or ()) == ["all"]:
        return "all"
    return parse_cameras(values, "--depth")


def convert_lerobot(
    input_dir: str,
    output_dir: str,
    name: str,
    cameras=None,
    state: str = "observation.state",
    action: str = "action",
    point_cloud: str | None = None,
    image_encoding: str = "png",
    overwrite: bool = False,
    strict: bool = False,
    tolerance_s: float = DEFAULT_TOLERANCE_S,
    image_size=None,
    progress: bool = True,
    depth=None,
) -> ConversionReport:
    """Converts a LeRobot dataset into the RLDS dataset OUTPUT/NAME/1.0.0.

    Args:
      input_dir: the LeRobot dataset root (meta/info.json).
      output_dir, name: the dataset goes to OUTPUT/NAME/1.0.0.
      cameras: ((LeRobot key, camera name), ...), or None for every image/video feature.
      state, action: LeRobot feature keys of the state and action vectors.
      point_cloud: the key of an (N, 3|6) float feature, or None for a 2D-only dataset.
      image_encoding: "png" or "jpeg" in the RLDS dataset.
      overwrite, strict, progress: as `convert_sources`.
      tolerance_s: the largest gap between a frame's timestamp and its video frame.
      image_size: (H, W) to resize every camera to, or None to keep the stored (shared) size.
      depth: ((LeRobot depth-map key, camera name), ...) to read into each episode's `depth`, "all" for
        every depth map of the dataset, or None to read none.
    Raises:
      FileNotFoundError: input_dir is not a LeRobot dataset root.
      LeRobotFormatError: unreadable metadata, or a mapped key the dataset lacks.
      FileExistsError: the dataset exists and overwrite is False.
    """
    reader = LeRobotReader(input_dir, tolerance_s)
    default = reader.default_mapping()
    mapping = KeyMapping(cameras=cameras or default.cameras, state=state, action=action,
                         point_cloud=point_cloud or None, image_size=tuple(image_size) if image_size else None,
                         depth=default.depth if depth == "all" else tuple(depth or ()))
    spec = reader.spec(mapping, name, image_encoding)
    sources = [
        Source(label=reader.episode_label(episode), schema=lambda: spec,
               load=functools.partial(reader.read_episode, episode, mapping))
        for episode in reader.episodes
    ]
    return convert_sources(sources, output_dir, name, overwrite=overwrite, strict=strict, progress=progress,
                           description="convert LeRobot")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_output_arguments(parser, "LeRobot dataset root (holds meta/info.json)")
    parser.add_argument("--camera", action="append", default=[], metavar="LEROBOT_KEY=CAMERA",
                        help="an image/video feature and its camera name (repeatable; default: all)")
    parser.add_argument("--state", default="observation.state", help="state feature key")
    parser.add_argument("--action", default="action", help="action feature key")
    parser.add_argument("--point_cloud", "--point-cloud", default=None, help="an (N, 3|6) point-cloud feature key")
    parser.add_argument("--tolerance_s", type=float, default=DEFAULT_TOLERANCE_S,
                        help="largest gap between a frame's timestamp and its video frame (LeRobot's default)")
    parser.add_argument("--image_size", "--image-size", type=int, nargs=2, default=None, metavar=("H", "W"),
                        help="resize every camera to H W (needed when the cameras differ in size)")
    parser.add_argument("--depth", action="append", default=[], metavar="LEROBOT_KEY=CAMERA",
                        help="a depth-map feature to read, raw, into each episode's depth (repeatable; 'all': "
                             "every depth map; default: none)")
    args = parser.parse_args(argv)
    return run_conversion(lambda: convert_lerobot(
        args.input, args.output, dataset_name(args), cameras=parse_cameras(args.camera), state=args.state,
        action=args.action, point_cloud=args.point_cloud, image_encoding=args.image_encoding,
        overwrite=args.overwrite, strict=args.strict, tolerance_s=args.tolerance_s, image_size=args.image_size,
        depth=parse_depth(args.depth)),
        input_errors=(ValueError,))


if __name__ == "__main__":
    sys.exit(main())
