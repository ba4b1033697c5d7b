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
import os
from collections.abc import Callable, Sequence

from pointvla_jax.data.episodes import validate_episode
from pointvla_jax.data.features import DEFAULT_VERSION, DatasetSpec
from pointvla_jax.data.writer import write_dataset

# What a bad source raises: corrupt files OSError, layout and episode errors ValueError
# (EpisodeError, HDF5LayoutError, LeRobotFormatError); h5py and pyarrow raise KeyError /
# TypeError / IndexError on broken links, odd dtypes and short tables. All mean: skip, say why.
SOURCE_ERRORS = (OSError, ValueError, KeyError, TypeError, IndexError)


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
) -> ConversionReport:
    """Converts sources into the RLDS dataset OUTPUT/NAME/1.0.0 (module doc for the rules).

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
                episode = validate_episode(source.load(), majority)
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
