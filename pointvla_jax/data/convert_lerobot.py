"""Converts a LeRobot dataset (v3.0 or v2.1: parquet + mp4) into one RLDS dataset.

  python -m pointvla_jax.data.convert_lerobot --input LEROBOT_ROOT --output DIR --name NAME \
      [--camera observation.images.cam_high=cam_high ...] [--state observation.state] [--action action] \
      [--point_cloud observation.points] [--image_size H W] [--depth observation.images.top_depth=top ...]
      [--calibration calibration.json --crop-low X Y Z --crop-high X Y Z --num-points N]

LEROBOT_ROOT holds `meta/info.json` (a local copy of a LeRobot dataset). Every episode
is read with pyarrow and PyAV (`pointvla_jax.data.lerobot`: frames as LeRobot's reader
picks them), its task becomes `language_instruction`, and it is validated and written as
`convert_hdf5` does (`pointvla_jax.data.conversion`): episodes that fail are skipped and
reported, the dataset lands all or nothing in DIR/NAME/1.0.0, --strict writes nothing
when any episode is skipped. Without --camera every image/video feature is kept, named
by its last dotted part (observation.images.cam_high → cam_high); depth maps (lerobot's
`is_depth_map` features) are never cameras: --depth KEY=NAME (or --depth all) reads them into
each episode's `depth` (raw units, `pointvla_jax.data.lerobot.LeRobotReader.read_depth`) for a
depth → point-cloud step; without one they are not read.

With --calibration each step's cloud is made from the depth maps --depth names, through the
same `core.depth_pipeline` as `convert-hdf5 --calibration` (docs/data.md#lerobot-depth-with-a-calibration):
each --depth CAMERA names one of the calibration's cameras, exactly the cameras it fuses. LeRobot
stores integer depth in millimetres (depth_unit "mm"): such a camera's depth_scale must be 0.001;
float ("m") depth is metres, its depth_scale does not apply. A depth video turns invalid 0 pixels
into its quantizer's depth_min (lerobot's default 0.01 m) and clamps at depth_max (10 m), so the
camera's min_depth/max_depth must lie strictly inside (depth_min, depth_max) to drop them (a
warning says when they do not). Exit status: 0 when
the dataset was written, 1 when it was not, 2 when the input is not a LeRobot dataset,
a flag names a feature it lacks, or the dataset exists (without --overwrite).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import sys
import warnings

from pointvla_jax.data.conversion import (
    ConversionReport,
    Source,
    add_depth_arguments,
    add_output_arguments,
    convert_sources,
    dataset_name,
    depth_pipeline_from_args,
    run_conversion,
)
from pointvla_jax.data.lerobot import DEFAULT_TOLERANCE_S, KeyMapping, LeRobotFormatError, LeRobotReader

# LeRobot's integer depth unit ("mm") in metres: the depth_scale of a calibration camera reading it.
MILLIMETRE = 0.001


class DepthRangeWarning(UserWarning):
    """A calibration camera whose valid range keeps a depth video's clamped pixels (invalid 0 → depth_min,
    beyond range → depth_max) as points."""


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


def check_depth_calibration(reader: LeRobotReader, mapping: KeyMapping, pipeline, state_dim: int) -> list[str]:
    """Checks the depth maps `mapping.depth` names against a `DepthPipeline`'s cameras before any episode is
    read (module docstring), and returns the warnings (clamped video pixels the camera's range would keep).

    Raises:
      LeRobotFormatError: no --depth; --depth cameras other than the pipeline's; a depth map of another size
        than its camera; millimetre depth with a depth_scale other than 0.001; a self-filter reading a joint
        state of another length than the dataset's state.
    """
    cameras = {camera.name: camera for camera in pipeline.cameras}
    if not mapping.depth:
        suggestion = " ".join(f"--depth KEY={name}" for name in cameras)
        raise LeRobotFormatError(f"--calibration makes clouds from depth maps: name one for each of its cameras "
                                 f"{list(cameras)} ({suggestion}); the dataset's depth maps are "
                                 f"{reader.depth_keys or 'none'}")
    named = {camera: key for key, camera in mapping.depth}
    missing = [name for name in cameras if name not in named]
    unknown = [name for name in named if name not in cameras]
    if missing or unknown:
        raise LeRobotFormatError(
            f"--depth cameras {list(named)} do not match the calibration's cameras {list(cameras)}: "
            f"missing {missing}, not in the calibration {unknown}; name each depth map after its calibration "
            f"camera (--depth KEY=CAMERA, one per camera; --depth-cameras picks which of the calibration's cameras "
            f"are fused)")
    if pipeline.self_filter is not None and pipeline.self_filter.state_dim != state_dim:
        raise LeRobotFormatError(f"--calibration: the self-filter reads a joint state of "
                                 f"{pipeline.self_filter.state_dim} values, the dataset's {mapping.state} has "
                                 f"{state_dim}")
    notes = []
    for name, key in named.items():
        camera, feature = cameras[name], reader.depth_feature(key)
        where = f"--depth {key}={name}"
        if tuple(feature.image_size) != camera.shape:
            raise LeRobotFormatError(f"{where}: the depth map is {feature.image_size[0]}x{feature.image_size[1]} "
                                     f"(H x W), calibration camera {name!r} {camera.height}x{camera.width}")
        if feature.unit == "mm" and camera.depth_scale != MILLIMETRE:
            raise LeRobotFormatError(
                f"{where}: lerobot stores this depth map in millimetres (depth_unit 'mm'), but calibration camera "
                f"{name!r} has depth_scale {camera.depth_scale:g} (metres per raw unit); give it depth_scale "
                f"{MILLIMETRE} (float 'm' depth maps are metres, whatever the depth_scale)")
        quantizer = feature.quantizer
        if quantizer is None:
            continue
        floor = f"{quantizer.depth_min:g} m"
        if camera.min_depth <= quantizer.depth_min:
            notes.append(f"{where}: calibration camera {name!r} has min_depth {camera.min_depth:g} m <= the depth "
                         f"video's depth_min {floor}: its invalid (0) pixels, which the video stores as {floor}, "
                         f"become points {floor} from the camera unless the crop box drops them; give a min_depth "
                         f"above {floor}")
        if camera.max_depth >= quantizer.depth_max:
            notes.append(f"{where}: calibration camera {name!r} has max_depth {camera.max_depth:g} m >= the depth "
                         f"video's depth_max {quantizer.depth_max:g} m: pixels beyond it, clamped to "
                         f"{quantizer.depth_max:g} m, become points unless the crop box drops them; give a "
                         f"max_depth below {quantizer.depth_max:g} m")
    return notes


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
    depth_pipeline=None,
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
      depth_pipeline: a `core.depth_pipeline.DepthPipeline` (`--calibration`): each step's cloud is made from
        the `depth` maps, named as its cameras, and the step's state (`check_depth_calibration`, a
        DepthRangeWarning for each camera range that keeps clamped video pixels); the dataset records it in
        depth_pipeline.json.
    Raises:
      FileNotFoundError: input_dir is not a LeRobot dataset root.
      LeRobotFormatError: unreadable metadata, a mapped key the dataset lacks, or depth maps that do not fit
        the depth pipeline's cameras.
      FileExistsError: the dataset exists and overwrite is False.
    """
    reader = LeRobotReader(input_dir, tolerance_s)
    default = reader.default_mapping()
    mapping = KeyMapping(cameras=cameras or default.cameras, state=state, action=action,
                         point_cloud=point_cloud or None, image_size=tuple(image_size) if image_size else None,
                         depth=default.depth if depth == "all" else tuple(depth or ()))
    if depth_pipeline is not None and point_cloud:
        raise LeRobotFormatError(f"--point_cloud {point_cloud} and --calibration: the clouds come from one of "
                                 "them (the stored feature, or the depth maps through the calibration)")
    spec = reader.spec(mapping, name, image_encoding)
    if depth_pipeline is not None:
        for note in check_depth_calibration(reader, mapping, depth_pipeline, spec.state_dim):
            warnings.warn(note, DepthRangeWarning, stacklevel=2)
        spec = dataclasses.replace(spec, point_dim=depth_pipeline.point_dim)
    sources = [
        Source(label=reader.episode_label(episode), schema=lambda: spec,
               load=functools.partial(reader.read_episode, episode, mapping))
        for episode in reader.episodes
    ]
    return convert_sources(sources, output_dir, name, overwrite=overwrite, strict=strict, progress=progress,
                           description="convert LeRobot", depth_pipeline=depth_pipeline)


def _print_warning(message, category, filename, lineno, file=None, line=None):
    print(f"warning: {message}", file=sys.stderr)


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
                             "every depth map; default: none; with --calibration: CAMERA is its camera)")
    add_depth_arguments(parser)
    args = parser.parse_args(argv)
    depth_pipeline = depth_pipeline_from_args(parser, args)
    with warnings.catch_warnings():
        warnings.simplefilter("always", DepthRangeWarning)
        warnings.showwarning = _print_warning
        return run_conversion(lambda: convert_lerobot(
            args.input, args.output, dataset_name(args), cameras=parse_cameras(args.camera), state=args.state,
            action=args.action, point_cloud=args.point_cloud, image_encoding=args.image_encoding,
            overwrite=args.overwrite, strict=args.strict, tolerance_s=args.tolerance_s, image_size=args.image_size,
            depth=parse_depth(args.depth), depth_pipeline=depth_pipeline),
            input_errors=(ValueError,))


if __name__ == "__main__":
    sys.exit(main())
