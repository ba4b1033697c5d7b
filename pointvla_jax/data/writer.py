"""Writes episodes as an RLDS TFDS dataset on local disk, all or nothing.

The dataset lands in `OUTPUT/NAME/VERSION/` and loads with
`tfds.builder_from_directory(OUTPUT/NAME/VERSION)`. It is written with
`tfds.core.SequentialWriter` into a staging folder beside the destination
(OUTPUT/.NAME-VERSION.staging-PID-*, `pointvla_jax.core.staging`) and
moved into place only once every episode is in, so a failure leaves nothing
half-written; the staging folders of writers that were killed are removed by the
next write of the same dataset.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterable, Mapping

from pointvla_jax.core.staging import make_staging_dir, replace_directory
from pointvla_jax.data.episodes import episode_to_example, validate_episode
from pointvla_jax.data.features import DatasetSpec, make_features

SPLIT = "train"  # RLDS datasets hold one split; train/val is chosen by episode when reading.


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
    staging = make_staging_dir(output_dir, name, version)  # removes those of killed writers first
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
        replace_directory(staged, final)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return final
