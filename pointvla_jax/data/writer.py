"""Writes episodes as an RLDS TFDS dataset on local disk, all or nothing.

The dataset lands in `OUTPUT/NAME/VERSION/` and loads with
`tfds.builder_from_directory(OUTPUT/NAME/VERSION)`. It is written with
`tfds.core.SequentialWriter` into a temporary folder beside the destination and
moved into place only once every episode is in, so a failure leaves nothing
half-written; the staging folders of writers that were killed are removed by the
next write of the same dataset.
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
from collections.abc import Iterable, Mapping

from pointvla_jax.data.episodes import episode_to_example, validate_episode
from pointvla_jax.data.features import DatasetSpec, make_features

SPLIT = "train"  # RLDS datasets hold one split; train/val is chosen by episode when reading.
STAGING_MARK = ".staging-"  # staging folders: OUTPUT/.NAME-VERSION.staging-PID-RANDOM


def dataset_dir(output_dir: str, spec: DatasetSpec) -> str:
    """Where `write_dataset` puts the dataset: OUTPUT/NAME/VERSION."""
    return os.path.join(output_dir, spec.name, spec.version)


def write_dataset(
    episodes: Iterable[Mapping],
    output_dir: str,
    spec: DatasetSpec,
    overwrite: bool = False,
    episodes_per_shard: int = 16,
) -> str:
    """Writes episodes (see `pointvla_jax.data.episodes`) as one RLDS dataset.

    Args:
      episodes: episode dicts; each is validated against `spec` before it is written.
      output_dir: parent folder; the dataset goes to OUTPUT/NAME/VERSION.
      spec: cameras, sizes, point cloud channels of the dataset.
      overwrite: replace an existing dataset at the destination.
      episodes_per_shard: episodes per TFRecord file.
    Returns:
      The dataset folder OUTPUT/NAME/VERSION.
    Raises:
      EpisodeError: an invalid episode (nothing is written).
      FileExistsError: the destination exists and overwrite is False.
      ValueError: no episodes.
    """
    examples = (episode_to_example(validate_episode(episode, spec)) for episode in episodes)
    return write_examples(examples, make_features(spec), output_dir, spec.name, spec.version, overwrite,
                          episodes_per_shard, "PointVLA RLDS episodes (pointvla_jax.data.writer).")


def write_examples(
    examples: Iterable[Mapping],
    features,
    output_dir: str,
    name: str,
    version: str,
    overwrite: bool = False,
    episodes_per_shard: int = 16,
    description: str = "RLDS episodes",
) -> str:
    """Writes TFDS examples of any feature schema to OUTPUT/NAME/VERSION, all or nothing.

    Stale staging folders of earlier runs that died (their process is gone) are removed first.

    Args:
      examples: example dicts matching `features` (one an episode).
      features: the `tfds.features.FeaturesDict` of an example.
      output_dir, name, version: the destination OUTPUT/NAME/VERSION.
      overwrite: replace an existing dataset there.
      episodes_per_shard: examples per TFRecord file.
      description: the dataset description stored in dataset_info.json.
    Returns:
      The dataset folder.
    """
    import tensorflow_datasets as tfds  # slow import: only where TFDS is needed

    final = os.path.join(output_dir, name, version)
    if os.path.exists(final) and not overwrite:
        raise FileExistsError(f"{final} exists; pass overwrite=True (--overwrite) to replace it")
    os.makedirs(output_dir, exist_ok=True)
    remove_stale_staging(output_dir, name, version)
    staging = tempfile.mkdtemp(prefix=_staging_prefix(name, version), dir=output_dir)
    try:
        staged = os.path.join(staging, name, version)
        os.makedirs(staged)
        info = tfds.core.DatasetInfo(
            builder=tfds.core.DatasetIdentity(name=name, version=version, data_dir=staged, module_name=""),
            description=description,
            features=features,
        )
        writer = tfds.core.SequentialWriter(info, max_examples_per_shard=episodes_per_shard)
        writer.initialize_splits([SPLIT])
        count = 0
        for example in examples:
            writer.add_examples({SPLIT: [example]})
            count += 1
        if count == 0:
            raise ValueError(f"no episodes to write for dataset {name}")
        writer.close_splits([SPLIT])
        if os.path.exists(final):
            shutil.rmtree(final)
        os.makedirs(os.path.dirname(final), exist_ok=True)
        os.replace(staged, final)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return final


def _staging_prefix(name: str, version: str, pid: int | None = None) -> str:
    return f".{name}-{version}{STAGING_MARK}{os.getpid() if pid is None else pid}-"


def remove_stale_staging(output_dir: str, name: str, version: str) -> list[str]:
    """Removes the staging folders of OUTPUT/NAME/VERSION left by killed writers; returns them.

    Only folders named by this module's pattern (`.NAME-VERSION.staging-PID-*`) whose process
    no longer runs on this machine are touched, so a conversion running beside this one keeps its own.
    """
    removed = []
    prefix = f".{name}-{version}{STAGING_MARK}"
    for entry in os.listdir(output_dir) if os.path.isdir(output_dir) else ():
        match = re.fullmatch(re.escape(prefix) + r"(\d+)-[A-Za-z0-9_]+", entry)
        path = os.path.join(output_dir, entry)
        if match and os.path.isdir(path) and not _process_alive(int(match.group(1))):
            shutil.rmtree(path, ignore_errors=True)
            removed.append(path)
    return removed


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True
