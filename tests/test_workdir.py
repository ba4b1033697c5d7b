"""The dataset fingerprint a resume checks (`training.workdir.check_dataset_fingerprints`), in process."""

import os

import ml_collections
import pytest

from pointvla_jax.data.synthetic import write_synthetic_dataset
from pointvla_jax.training import workdir as workdir_module
from pointvla_jax.training.workdir import FINGERPRINT_FILE, WorkdirMismatchError, check_dataset_fingerprints


def _config(path: str) -> ml_collections.ConfigDict:
    return ml_collections.ConfigDict({"data": {"datasets": {"main": {"path": path}}}})


def test_a_dataset_rewritten_with_the_same_episode_count_is_refused_by_name_a_copy_accepted(tmp_path, monkeypatch):
    dataset = write_synthetic_dataset(str(tmp_path / "data"), num_episodes=2, steps=4, image_size=8, num_points=8)
    workdir = str(tmp_path / "w")
    os.makedirs(workdir)
    check_dataset_fingerprints(workdir, _config(dataset), resumes=False)  # the run starts: recorded
    assert os.path.isfile(os.path.join(workdir, FINGERPRINT_FILE))

    hashed = []
    sha256 = workdir_module._sha256
    monkeypatch.setattr(workdir_module, "_sha256", lambda path: hashed.append(path) or sha256(path))
    check_dataset_fingerprints(workdir, _config(dataset), resumes=True)
    assert hashed == []  # untouched files (same size and mtime) are not read again
    touched = os.path.join(dataset, sorted(os.listdir(dataset))[0])
    os.utime(touched, (1, 1))  # as a copy leaves it: new times, the same bytes
    check_dataset_fingerprints(workdir, _config(dataset), resumes=True)  # re-hashed, and accepted
    assert hashed == [touched]

    # The same 2 episodes with other numbers, written over the old ones at the same path.
    write_synthetic_dataset(
        str(tmp_path / "data"), num_episodes=2, steps=4, image_size=8, num_points=8, seed=1, overwrite=True
    )
    with pytest.raises(WorkdirMismatchError) as refused:
        check_dataset_fingerprints(workdir, _config(dataset), resumes=True)
    message = str(refused.value)
    assert f"the datasets changed since the run in workdir {workdir} started" in message
    assert f"dataset 'main' at {dataset}: " in message and ".tfrecord" in message and " changed" in message
    assert "--config.workdir=NEW_DIR" in message


def test_a_training_workdir_given_as_an_export_or_init_checkpoint_names_its_export(tmp_path):
    import json

    from pointvla_jax.core.errors import CheckpointError
    from pointvla_jax.policy import Policy
    from pointvla_jax.policy.checkpoint import read_description

    workdir = tmp_path / "w"
    (workdir / "checkpoints" / "3").mkdir(parents=True)
    (workdir / "export").mkdir()
    (workdir / "processor").mkdir()
    (workdir / "config.json").write_text(json.dumps({"model": {}, "num_steps": 3}))  # the training config
    (workdir / "dataset_statistics.json").write_text("{}")
    expected = f"{workdir} is not a checkpoint; it looks like a training workdir: its export is {workdir / 'export'}"
    with pytest.raises(CheckpointError) as as_init:  # init_checkpoint=W reads it so
        read_description(str(workdir))
    with pytest.raises(CheckpointError) as as_export:  # serve --checkpoint W
        Policy.load(str(workdir))
    for raised in (as_init, as_export):
        assert str(raised.value) == expected and "convert" not in str(raised.value)
