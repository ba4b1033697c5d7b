"""Dataset folders: opening NAME/VERSION with an error that says where the dataset is when the path is wrong."""

from __future__ import annotations

import glob
import os

DATASET_INFO = "dataset_info.json"  # what TFDS writes into every NAME/VERSION folder


def find_datasets_below(path: str, depth: int = 2) -> list[str]:
    """The dataset folders (holding dataset_info.json) up to `depth` levels below `path`, sorted."""
    found = []
    for level in range(1, depth + 1):
        pattern = os.path.join(path, *(["*"] * level), DATASET_INFO)
        found += [os.path.dirname(p) for p in glob.glob(pattern)]
    return sorted(found)


def check_dataset_dir(path: str, what: str = "dataset path") -> None:
    """Raises FileNotFoundError saying what a dataset folder is and where one is, when `path` is not one.

    Args:
      path: should be a TFDS dataset folder NAME/VERSION (it holds dataset_info.json).
      what: names the setting in the message (e.g. "config.datasets.main.path").
    """
    expected = "a dataset folder NAME/VERSION (it holds dataset_info.json), as the converters print"
    if not path:
        raise FileNotFoundError(f"{what} is empty; expected {expected}")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{what} {path} does not exist; expected {expected}")
    if not os.path.isdir(path):
        raise FileNotFoundError(f"{what} {path} is a file; expected {expected}")
    if os.path.exists(os.path.join(path, DATASET_INFO)):
        return
    below = find_datasets_below(path)
    if below:
        shown = ", ".join(below[:5]) + (f" (and {len(below) - 5} more)" if len(below) > 5 else "")
        raise FileNotFoundError(f"{what} {path} is not a dataset folder but holds datasets: use one of {shown}")
    if os.path.exists(os.path.join(path, "meta", "info.json")):
        raise FileNotFoundError(f"{what} {path} is a LeRobot dataset; convert it first with "
                                "python -m pointvla_jax.data.convert_lerobot --input ... --output ... --name ...")
    if glob.glob(os.path.join(path, "*.hdf5")) or glob.glob(os.path.join(path, "*.h5")):
        raise FileNotFoundError(f"{what} {path} holds HDF5 episodes; convert them first with "
                                "python -m pointvla_jax.data.convert_hdf5 --input ... --output ...")
    raise FileNotFoundError(f"{what} {path} has no {DATASET_INFO}; expected {expected}")


def open_dataset(path: str, what: str = "dataset path"):
    """`tfds.builder_from_directory(path)` after `check_dataset_dir`."""
    import tensorflow_datasets as tfds

    check_dataset_dir(path, what)
    return tfds.builder_from_directory(path)
