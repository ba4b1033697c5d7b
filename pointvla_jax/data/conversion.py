"""The conversion driver every importer shares: one schema, per-episode validation, a skip report, an atomic write.

An importer (HDF5 folders, LeRobot datasets) describes its episodes as `Source`s:
a label (a file, `ROOT episode 12`), a cheap `schema()` (the `DatasetSpec` the
episode implies, read from headers, not pixels) and a `load()` (the episode
dict of `pointvla_jax.data.episodes`). `convert_sources` then

1. reads every schema and keeps the majority one (ties: the first source's);
   sources that disagree are skipped, the report saying how they differ;
2. loads, validates and writes the episodes one at a time (memory: one
   episode), skipping and reporting those that fail;
3. writes all or nothing (`writer.write_dataset`); with `strict`, nothing at
   all when any source was skipped.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import os
from collections.abc import Callable, Sequence

from pointvla_jax.data.episodes import validate_episode
from pointvla_jax.data.features import DEFAULT_VERSION, DatasetSpec
from pointvla_jax.data.writer import write_dataset

# What a bad source raises: corrupt files OSError, layout and episode errors ValueError
# (EpisodeError, HDF5LayoutError, LeRobotFormatError); h5py and pyarrow raise KeyError /
# TypeError / IndexError on broken links, odd dtypes and short tables. All mean: skip, say why.
SOURCE_ERRORS = (OSError, ValueError, KeyError, TypeError, IndexError)
# Beside dataset_info.json: the depth pipeline (`DepthPipeline.to_json`) the dataset's clouds were made with.
DEPTH_PIPELINE_FILE = "depth_pipeline.json"


@dataclasses.dataclass(frozen=True)
class Source:
    """One episode to convert: `schema()` is cheap, `load()` reads it whole."""

    label: str
    schema: Callable[[], DatasetSpec]
    load: Callable[[], dict]


@dataclasses.dataclass
class ConversionReport:
    """What a conversion did: sources written, sources skipped (label, reason), the schema, where."""

    converted: list[str] = dataclasses.field(default_factory=list)
    skipped: list[tuple[str, str]] = dataclasses.field(default_factory=list)
    dataset_dir: str | None = None
    spec: DatasetSpec | None = None
    strict_refused: bool = False

    def summary(self) -> str:
        lines = [f"converted {len(self.converted)} episode(s), skipped {len(self.skipped)}"]
        if self.spec is not None:
            lines.append(f"schema: {describe_spec(self.spec)}")
        lines += [f"  SKIPPED {os.path.basename(label)}: {reason}" for label, reason in self.skipped]
        if self.strict_refused:
            lines.append("--strict: episodes were skipped, so nothing was written")
        lines.append(f"dataset: {self.dataset_dir}" if self.dataset_dir else "no dataset written")
        return "\n".join(lines)


def describe_spec(spec: DatasetSpec) -> str:
    """The schema of a spec in one line (cameras, image size, dimensions)."""
    height, width = spec.image_size
    return (f"cameras {list(spec.cameras)} {height}x{width}, state {spec.state_dim}, action {spec.action_dim}, "
            f"point_dim {spec.point_dim}")


SCHEMA_FIELDS = ("cameras", "image_size", "state_dim", "action_dim", "point_dim")


def spec_difference(spec: DatasetSpec, reference: DatasetSpec) -> str:
    """How `spec` differs from `reference`, field by field (e.g. "cameras ['top'] vs ['top', 'wrist']")."""
    return ", ".join(f"{field} {getattr(spec, field)!r} vs {getattr(reference, field)!r}"
                     for field in SCHEMA_FIELDS if getattr(spec, field) != getattr(reference, field))


class StrictAbort(Exception):
    """Raised inside the episode stream under `strict` so the writer removes what it staged."""


def convert_sources(
    sources: Sequence[Source],
    output_dir: str,
    name: str,
    overwrite: bool = False,
    strict: bool = False,
    progress: bool = True,
    description: str = "convert",
    depth_pipeline=None,
) -> ConversionReport:
    """Converts sources into the RLDS dataset OUTPUT/NAME/1.0.0 (module doc for the rules).

    With `depth_pipeline` (a `core.depth_pipeline.DepthPipeline`) each episode's raw depth becomes its
    clouds (`validate_episode`), and the dataset folder records the pipeline in DEPTH_PIPELINE_FILE.

    Returns:
      The report; `dataset_dir` is None when nothing was written (no episode converted, or
      `strict` and a source skipped).
    Raises:
      FileExistsError: the dataset exists and `overwrite` is False (checked before reading).
    """
    from tqdm import tqdm

    destination = os.path.join(output_dir, name, DEFAULT_VERSION)
    if os.path.exists(destination) and not overwrite:  # say so before reading anything
        raise FileExistsError(f"{destination} exists; pass --overwrite to replace it")
    report = ConversionReport()
    schemas = {}
    for source in tqdm(sources, desc=f"{description} {name}: schemas", unit="episode", disable=not progress,
                       leave=False):
        try:
            schemas[source.label] = source.schema()
        except SOURCE_ERRORS as e:
            report.skipped.append((source.label, f"{type(e).__name__}: {e}"))
    if not schemas:
        return report
    counts = collections.Counter(schemas.values())
    majority = max(counts, key=lambda spec: (counts[spec], -list(schemas.values()).index(spec)))
    report.spec = majority
    agreeing = []
    for source in sources:
        spec = schemas.get(source.label)
        if spec is None:
            continue
        if spec != majority:
            report.skipped.append((source.label, f"schema differs from the majority ({counts[majority]} of "
                                                 f"{len(schemas)} episodes): {spec_difference(spec, majority)}"))
        else:
            agreeing.append(source)
    if strict and report.skipped:
        report.strict_refused = True
        return report

    bar = tqdm(total=len(agreeing), desc=f"{description} {name}", unit="episode", disable=not progress)

    def episodes():
        for source in agreeing:
            try:
                episode = validate_episode(source.load(), majority, depth_pipeline=depth_pipeline)
            except SOURCE_ERRORS as e:
                report.skipped.append((source.label, f"{type(e).__name__}: {e}"))
                if strict:
                    raise StrictAbort from e
                continue
            finally:
                bar.update(1)
            report.converted.append(source.label)
            yield episode

    try:
        report.dataset_dir = write_dataset(episodes(), output_dir, majority, overwrite=overwrite)
        if depth_pipeline is not None:
            with open(os.path.join(report.dataset_dir, DEPTH_PIPELINE_FILE), "w") as handle:
                json.dump(depth_pipeline.to_json(), handle, indent=2)
    except StrictAbort:
        report.strict_refused = True
        report.converted.clear()
    except ValueError:
        if report.converted:  # "no episodes to write" is the only expected ValueError here
            raise
    finally:
        bar.close()
    return report


def exit_status(report: ConversionReport) -> int:
    """0 when the dataset was written, 1 when nothing was (no episode converted, or --strict and a skip)."""
    return 0 if report.dataset_dir is not None else 1


def add_output_arguments(parser, input_help: str) -> None:
    """The flags every conversion CLI has: --input, --output, --name, --image-encoding, --overwrite, --strict."""
    parser.add_argument("--input", required=True, help=input_help)
    parser.add_argument("--output", required=True, help="parent folder of the RLDS dataset")
    parser.add_argument("--name", default=None, help="dataset name (default: the input folder's name)")
    parser.add_argument("--image-encoding", default="png", choices=("png", "jpeg"))
    parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    parser.add_argument("--strict", action="store_true", help="write nothing and exit 1 if any episode is skipped")


def add_depth_arguments(parser) -> None:
    """The flags that make clouds from raw depth at conversion (`depth_pipeline_from_args`)."""
    group = parser.add_argument_group("clouds from depth cameras (docs/data.md#depth-cameras)")
    group.add_argument("--calibration", default=None, metavar="FILE",
                       help="calibration file (JSON or YAML) of the depth cameras and the robot's self-filter: "
                            "each step's cloud is made from their raw depth")
    group.add_argument("--depth-cameras", nargs="+", default=None, metavar="CAMERA",
                       help="the calibration's cameras to fuse, in order (default: all of them)")
    group.add_argument("--crop-low", nargs=3, type=float, default=None, metavar=("X", "Y", "Z"),
                       help="workspace box, robot base frame, metres (needed with --calibration)")
    group.add_argument("--crop-high", nargs=3, type=float, default=None, metavar=("X", "Y", "Z"))
    group.add_argument("--num-points", type=int, default=1024, help="points per step (default 1024)")
    group.add_argument("--sampling", default="farthest", choices=("farthest", "uniform"))
    group.add_argument("--voxel-size", type=float, default=0.0, metavar="M",
                       help="a voxel grid of M metres before sampling (0: none)")


def depth_pipeline_from_args(parser, args):
    """The `DepthPipeline` of `add_depth_arguments`' flags (None without --calibration); a bad flag or
    calibration file exits through `parser.error` with one line naming it, before any episode is read."""
    from pointvla_jax.core.cameras import CalibrationError
    from pointvla_jax.core.depth_pipeline import pipeline_from_calibration

    if args.calibration is None:
        given = [flag for flag, value in (("--depth-cameras", args.depth_cameras), ("--crop-low", args.crop_low),
                                          ("--crop-high", args.crop_high), ("--voxel-size", args.voxel_size))
                 if value]
        if given:
            parser.error(f"{', '.join(given)}: only with --calibration (the depth cameras' calibration file)")
        return None
    if args.crop_low is None or args.crop_high is None:
        parser.error("--calibration needs the workspace box: --crop-low X Y Z --crop-high X Y Z (metres, robot "
                     "base frame)")
    point_dim = getattr(args, "point_dim", 3)
    if point_dim == 0:
        parser.error("--calibration makes clouds; --point-dim 0 drops them (give 3 or 6)")
    if args.num_points < 1:
        parser.error(f"--num-points: must be >= 1, got {args.num_points}")
    if not args.voxel_size >= 0:
        parser.error(f"--voxel-size: must be >= 0 metres, got {args.voxel_size}")
    try:
        return pipeline_from_calibration(args.calibration, args.crop_low, args.crop_high, args.num_points,
                                         cameras=tuple(args.depth_cameras or ()), point_dim=point_dim,
                                         sampling=args.sampling, voxel_size=args.voxel_size)
    except CalibrationError as error:
        parser.error(f"--calibration: {error}")


def dataset_name(args) -> str:
    """--name, or the input folder's name."""
    return args.name or os.path.basename(os.path.normpath(args.input))


def run_conversion(convert: Callable[[], ConversionReport], input_errors=()) -> int:
    """Runs a CLI's conversion: prints the report and returns the exit status (module doc of the CLIs).

    Input errors (a missing or wrong input, an existing dataset, and `input_errors`) and a full disk
    print `error: ...` on stderr and give 2.
    """
    import sys

    from pointvla_jax.core.errors import disk_full_cause

    try:
        report = convert()
    except (FileNotFoundError, FileExistsError, *input_errors) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # a full disk (Python's OSError or TensorFlow's text of it): one line too
        cause = disk_full_cause(e)
        if cause is None:
            raise
        print(f"error: the disk filled up while writing the dataset ({cause}): free space and run it again",
              file=sys.stderr)
        return 2
    print(report.summary())
    return exit_status(report)
