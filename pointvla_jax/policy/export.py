"""A policy export: everything inference needs, in one directory, readable without the training config.

Layout:
  params/ + config.json        the model (`pointvla_jax.policy.checkpoint`: `load_pointvla` reads it)
  dataset_statistics.json      normalisation of state and actions, per dataset
  processor/                   tokenizer, chat template and image-processor config
  policy.json                  `PolicySpec`: how an observation becomes model inputs

Exports written before policy.json existed still load when the training config they came from
supplies the spec (`spec_from_config`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from pointvla_jax.core.errors import CheckpointError, DiskFullError, disk_full_cause, space_report
from pointvla_jax.core.run_lock import DirectoryLock
from pointvla_jax.core.staging import make_staging_dir, replace_directory
from pointvla_jax.data.normalization import STATISTICS_FILE, load_statistics, save_statistics
from pointvla_jax.models.pointvla import PointVLA
from pointvla_jax.policy.checkpoint import check_output_dir, load_pointvla, save_pointvla

PROCESSOR_DIR = "processor"
SPEC_FILE = "policy.json"
SPEC_FORMAT = "pointvla_jax.policy/1"
EXPORT_DTYPES = ("float32", "bfloat16")


@dataclasses.dataclass(frozen=True)
class PointCloudSpec:
    """The training pipeline's point preprocessing: crop to [crop_low, crop_high], sample to num_points.

    depth: where the clouds came from, when the data was made from depth cameras: {"cameras": {NAME:
      calibration entry}, "self_filter": SelfFilterSpec JSON or None, "voxel_size": metres} (the
      calibration file's format, docs/data.md#depth-cameras). With it a policy takes raw depth frames
      (`observation["depth"]`) and builds its cloud with `depth_pipeline()`, as the data's conversion did.
    """

    point_dim: int
    num_points: int
    crop_low: tuple[float, float, float]
    crop_high: tuple[float, float, float]
    sampling: str = "uniform"  # or "farthest" (points.SAMPLING_METHODS)
    depth: dict | None = None

    def depth_pipeline(self, empty_point_cloud: str = "error", where: str = SPEC_FILE):
        """The `core.depth_pipeline.DepthPipeline` of `depth` with this crop and sampling (None without)."""
        from pointvla_jax.core.depth_pipeline import DepthPipeline

        if self.depth is None:
            return None
        return DepthPipeline.from_json(
            {**self.depth, "crop_low": list(self.crop_low), "crop_high": list(self.crop_high),
             "num_points": self.num_points, "point_dim": self.point_dim, "sampling": self.sampling,
             "empty_point_cloud": empty_point_cloud}, f"{where}: point_cloud.depth")


def depth_description(pipeline) -> dict:
    """`PointCloudSpec.depth` of a `DepthPipeline`: its cameras, self-filter and voxel grid."""
    values = pipeline.to_json()
    return {key: values[key] for key in ("cameras", "self_filter", "voxel_size")}


@dataclasses.dataclass(frozen=True)
class PolicySpec:
    """How observations reach the model, as in training.

    cameras: camera → (H, W) the processor resizes to, or None (the image processor's own resize);
      in the order the prompt shows them.
    image_size: (H, W) the data pipeline resized images to before the processor, or None (stored size).
    max_length: the processor's sequence length (every batch is padded to it: one compilation).
    point_cloud: the point preprocessing, or None for a 2D policy.
    datasets: names of the training datasets (keys of the statistics).
    reasoning: whether the model was trained to generate its reasoning before the actions.
    """

    cameras: dict[str, tuple[int, int] | None]
    max_length: int
    image_size: tuple[int, int] | None = None
    point_cloud: PointCloudSpec | None = None
    datasets: tuple[str, ...] = ()
    reasoning: bool = True

    def to_json(self) -> dict:
        return {"format": SPEC_FORMAT, **dataclasses.asdict(self)}

    @classmethod
    def from_json(cls, values: dict, where: str = SPEC_FILE) -> "PolicySpec":
        if values.get("format") != SPEC_FORMAT:
            raise CheckpointError(f"{where}: format {values.get('format')!r}, expected {SPEC_FORMAT!r}")
        values = {k: v for k, v in values.items() if k != "format"}
        points = values.get("point_cloud")
        return cls(cameras={k: tuple(v) if v else None for k, v in values["cameras"].items()},
                   max_length=int(values["max_length"]),
                   image_size=tuple(values["image_size"]) if values.get("image_size") else None,
                   point_cloud=None if points is None else PointCloudSpec(
                       int(points["point_dim"]), int(points["num_points"]), tuple(points["crop_low"]),
                       tuple(points["crop_high"]), points.get("sampling", "uniform"), points.get("depth")),
                   datasets=tuple(values.get("datasets", ())), reasoning=bool(values.get("reasoning", True)))


def spec_from_config(config: ml_collections.ConfigDict, injects_points: bool) -> PolicySpec:
    """The spec of a training config (its `processor` and `data` sections): what the pipeline did."""
    from pointvla_jax.data.pipeline import depth_pipeline_of

    points = config.data.point_cloud
    depth = None
    if injects_points and points.get("calibration"):
        depth = depth_description(depth_pipeline_of(config.data))
    elif injects_points:
        depth = recorded_depth_description(config.data)
    return PolicySpec(
        cameras={name: tuple(size) if size else None for name, size in config.processor.camera_sizes.items()},
        max_length=int(config.processor.max_length),
        image_size=tuple(config.data.image_size) or None,
        point_cloud=PointCloudSpec(int(points.point_dim), int(points.num_points), tuple(points.crop_low),
                                   tuple(points.crop_high), str(points.sampling), depth) if injects_points else None,
        datasets=tuple(config.data.datasets.keys()),
        reasoning=bool(config.get("use_reasoning", True)))


def recorded_depth_description(data_config: ml_collections.ConfigDict) -> dict | None:
    """`PointCloudSpec.depth` of the depth pipeline the training datasets' clouds were converted with
    (their `depth_pipeline.json`, `data.conversion`), when every dataset records the same one; else None."""
    from pointvla_jax.core.depth_pipeline import DepthPipeline
    from pointvla_jax.data.conversion import DEPTH_PIPELINE_FILE

    described = []
    for entry in data_config.datasets.values():
        path = os.path.join(str(entry.get("path", "")), DEPTH_PIPELINE_FILE)
        if not os.path.isfile(path):
            return None
        with open(path) as handle:
            described.append(depth_description(DepthPipeline.from_json(json.load(handle), path)))
    return described[0] if described and all(d == described[0] for d in described) else None


def cast_params(params, dtype: str):
    """`params` as host numpy arrays of `dtype` ("float32" or "bfloat16")."""
    if dtype not in EXPORT_DTYPES:
        raise ValueError(f"export dtype must be one of {EXPORT_DTYPES}, got {dtype!r}")
    return jax.tree_util.tree_map(lambda x: np.asarray(jnp.asarray(x, dtype)), jax.device_get(params))


def write_export(directory: str, model: PointVLA, params, statistics: dict, processor_dir: str, spec: PolicySpec,
                 dtype: str = "float32", overwrite: bool = False, **metadata) -> str:
    """Writes an export of `params` (cast to `dtype`); returns the directory.

    All or nothing: the export is assembled in a staging folder beside `directory` and swapped in when
    complete, so an existing export stays whole until then (and may even be the one `processor_dir` is
    read from). An existing `directory` needs `overwrite=True`, and must be a checkpoint of this format.
    A second process exporting to `directory` at the same time gets DirectoryBusyError (`core.run_lock`);
    a full disk is a DiskFullError of one line (the previous export, if any, is untouched).
    """
    with DirectoryLock.for_output(directory, "an export"):  # one writer: a second one is refused at once
        directory = check_output_dir(directory, overwrite)
        parent, name = os.path.split(directory)
        staging = make_staging_dir(parent, name, "export")
        cast = cast_params(params, dtype)
        try:
            staged = save_pointvla(os.path.join(staging, name), model, cast, export_dtype=dtype, **metadata)
            save_statistics(statistics, os.path.join(staged, STATISTICS_FILE))
            shutil.copytree(processor_dir, os.path.join(staged, PROCESSOR_DIR))
            with open(os.path.join(staged, SPEC_FILE), "w") as handle:
                json.dump(spec.to_json(), handle, indent=2)
            replace_directory(staged, directory)
        except Exception as error:
            cause = disk_full_cause(error)
            if cause is None:
                raise
            needed = sum(leaf.nbytes for leaf in jax.tree_util.tree_leaves(cast))
            before = ("the previous export there is unchanged" if os.path.isdir(directory)
                      else "nothing was written there")
            raise DiskFullError(f"no space left on device while writing the export {directory} "
                                f"({space_report(parent, needed)}; {cause}); {before}") from None
        finally:
            shutil.rmtree(staging, ignore_errors=True)
    return directory


def read_export(directory: str, config: ml_collections.ConfigDict | None = None
                ) -> tuple[PointVLA, dict, dict, str, PolicySpec]:
    """(model, float32 params, statistics, processor directory, spec) of an export.

    `config` (the training config) supplies the spec of an export without policy.json; it is not
    read when the export has one.
    """
    directory = os.path.abspath(directory)
    if not os.path.isdir(directory):
        raise ValueError(f"export directory {directory!r} does not exist")
    missing = [name for name in (STATISTICS_FILE, PROCESSOR_DIR) if not os.path.exists(os.path.join(directory, name))]
    if missing:
        raise CheckpointError(f"{directory} is not a policy export: it lacks {missing} (a converted checkpoint "
                                    f"is a training starting point, `init_checkpoint`, not a policy)")
    model, params = load_pointvla(directory)
    params = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32), params)
    statistics = load_statistics(os.path.join(directory, STATISTICS_FILE))
    spec_path = os.path.join(directory, SPEC_FILE)
    if os.path.isfile(spec_path):
        with open(spec_path) as handle:
            spec = PolicySpec.from_json(json.load(handle), spec_path)
    elif config is not None:
        spec = spec_from_config(config, bool(model.config.expert.inject_blocks))
    else:
        raise CheckpointError(
            f"{directory} has no {SPEC_FILE} (exported before exports described their preprocessing): the "
            f"camera sizes, max_length and point-cloud settings must come from its training config: "
            f"Policy.load(directory, config=training_config), or re-export it with Policy.save")
    return model, params, statistics, os.path.join(directory, PROCESSOR_DIR), spec
