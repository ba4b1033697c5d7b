"""Converts a folder of ACT/DexVLA HDF5 episodes into one RLDS dataset.

  python -m pointvla_jax.data.convert_hdf5 --input DIR_OF_HDF5 --output DIR [--name NAME]
      [--calibration calibration.json --crop-low X Y Z --crop-high X Y Z --num-points N]

With --calibration each step's cloud is made from the raw /observations/depth/<camera> frames of the
cameras the file names (uint16 raw units or float metres) by `core.depth_pipeline`: the cameras' lens
models and extrinsics, the crop box, the robot's self-filter posed by the step's qpos, then N points
(docs/data.md#depth-cameras); the dataset records that description in depth_pipeline.json.

Every `*.hdf5` / `*.h5` file in DIR_OF_HDF5 (sorted by name) is read
(`pointvla_jax.data.hdf5`) and validated (lengths agree, dtypes, shapes, no
NaN, non-empty point clouds); files that fail are skipped and reported by
name with the reason. The dataset schema (cameras, image size, dimensions)
is the one most files share (read from their headers first); files with
another are skipped, the report saying how they differ. The dataset is
written all or nothing to DIR/NAME/1.0.0 and loads with
`tfds.builder_from_directory`; with --strict nothing is written when any
file is skipped (`pointvla_jax.data.conversion`). Exit status: 0 when the
dataset was written, 1 when it was not (no file converted, or --strict and a
skipped file), 2 when the input folder is missing or the dataset exists
(without --overwrite).
"""

from __future__ import annotations

import argparse
import functools
import glob
import os
import sys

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
from pointvla_jax.data.hdf5 import read_hdf5_episode, read_hdf5_spec


def find_hdf5_files(input_dir: str) -> list[str]:
    """The HDF5 episode files in a folder (not recursive), sorted by name."""
    if not os.path.isdir(input_dir):
        raise FileNotFoundError(f"--input {input_dir} is not a folder")
    files = glob.glob(os.path.join(input_dir, "*.hdf5")) + glob.glob(os.path.join(input_dir, "*.h5"))
    if not files:
        below = sorted({os.path.dirname(p) for ext in ("hdf5", "h5")
                        for p in glob.glob(os.path.join(input_dir, "**", f"*.{ext}"), recursive=True)})
        hint = f"; folders below it that do: {below[:5]}" if below else ""
        raise FileNotFoundError(f"--input {input_dir} holds no *.hdf5 or *.h5 files{hint}")
    return sorted(files)


def convert_folder(
    input_dir: str,
    output_dir: str,
    name: str,
    cameras=None,
    point_dim: int = 3,
    image_encoding: str = "png",
    overwrite: bool = False,
    progress: bool = True,
    strict: bool = False,
    depth_pipeline=None,
) -> ConversionReport:
    """Converts every HDF5 episode of `input_dir` into the RLDS dataset OUTPUT/NAME/1.0.0.

    Args:
      input_dir: folder of HDF5 files.
      output_dir: parent folder of the dataset.
      name: dataset name.
      cameras: cameras to keep (all of each file's when None).
      point_dim: 3 or 6 for clouds back-projected from depth; 0 drops point clouds.
      image_encoding: "png" or "jpeg".
      overwrite: replace an existing dataset of that name.
      progress: show a tqdm bar.
      strict: write nothing when any file is skipped.
      depth_pipeline: a `core.depth_pipeline.DepthPipeline` (`--calibration`): each step's cloud is made
        from its cameras' raw depth and the step's joint state; None: stored clouds, or the per-file
        intrinsics path.
    Returns:
      The report; `dataset_dir` is None when nothing was written.
    """
    files = find_hdf5_files(input_dir)
    if depth_pipeline is not None:
        point_dim = depth_pipeline.point_dim
    depth_cameras = None if depth_pipeline is None else depth_pipeline.camera_names
    sources = [
        Source(
            label=path,
            schema=functools.partial(read_hdf5_spec, path, name, cameras, point_dim, image_encoding, depth_cameras),
            load=functools.partial(read_hdf5_episode, path, cameras=cameras, point_dim=point_dim,
                                   depth_cameras=depth_cameras),
        )
        for path in files
    ]
    return convert_sources(sources, output_dir, name, overwrite=overwrite, strict=strict, progress=progress,
                           depth_pipeline=depth_pipeline)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_output_arguments(parser, "folder of ACT/DexVLA HDF5 episodes")
    parser.add_argument("--cameras", nargs="+", default=None, help="cameras to keep (default: all)")
    parser.add_argument(
        "--point-dim", type=int, default=3, choices=(0, 3, 6),
        help="point channels kept: 3 = xyz, 6 = xyz + rgb (from the images when back-projecting depth); "
        "0 drops point clouds (a 2D-only dataset)",
    )
    add_depth_arguments(parser)
    args = parser.parse_args(argv)
    depth_pipeline = depth_pipeline_from_args(parser, args)
    return run_conversion(lambda: convert_folder(
        args.input, args.output, dataset_name(args), cameras=args.cameras, point_dim=args.point_dim,
        image_encoding=args.image_encoding, overwrite=args.overwrite, strict=args.strict,
        depth_pipeline=depth_pipeline))


if __name__ == "__main__":
    sys.exit(main())
