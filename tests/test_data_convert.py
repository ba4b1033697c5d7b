"""HDF5 (ACT/DexVLA layout) → RLDS conversion, good and bad files."""

import io
import os

import h5py
import numpy as np
import pytest
from data_helpers import CAMERAS, IMAGE_SIZE, tiny_episode

from pointvla_jax.data.convert_hdf5 import convert_folder, main


def write_hdf5(path, episode, depth=False, compress=False, drop=()):
    """Writes an episode dict (data_helpers) in the ACT/DexVLA HDF5 layout."""
    with h5py.File(path, "w") as root:
        root["action"] = episode["action"]
        root["language_raw"] = np.array([episode["language_instruction"].encode()])
        root["substep_reasonings"] = np.array([r.encode() for r in episode["reasoning"]])
        observations = root.create_group("observations")
        observations["qpos"] = episode["state"]
        images = observations.create_group("images")
        for cam in CAMERAS:
            if compress:
                from PIL import Image

                encoded = []
                for frame in episode["images"][cam]:
                    buffer = io.BytesIO()
                    Image.fromarray(frame).save(buffer, format="PNG")
                    encoded.append(np.frombuffer(buffer.getvalue(), np.uint8))
                padded = np.zeros((len(encoded), max(map(len, encoded)) + 7), np.uint8)
                for i, e in enumerate(encoded):
                    padded[i, : len(e)] = e
                images[cam] = padded
                root.attrs["compress"] = True
            else:
                images[cam] = episode["images"][cam]
        if depth:
            length = len(episode["state"])
            for group in ("depth", "intrinsics", "extrinsics"):
                observations.create_group(group)
            observations["depth/top"] = np.full((length, *IMAGE_SIZE), 0.5, np.float32)
            observations["intrinsics/top"] = np.array([[4.0, 0, 5], [0, 4, 4], [0, 0, 1]])
            observations["extrinsics/top"] = np.eye(4)
        elif "point_cloud" in episode:
            observations["point_cloud"] = np.stack(
                [c[:20] for c in episode["point_cloud"]]
            )  # a stored (T, N, 3) array
        for key in drop:
            del root[key]


@pytest.fixture(scope="module")
def hdf5_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("hdf5")
    write_hdf5(folder / "episode_0.hdf5", tiny_episode(4, 0, 3, "e0"))
    write_hdf5(folder / "episode_1.hdf5", tiny_episode(3, 1, 3, "e1"), depth=True)
    write_hdf5(folder / "episode_2.hdf5", tiny_episode(5, 2, 3, "e2"), compress=True)
    (folder / "corrupt.hdf5").write_bytes(b"\x89HDF\r\n\x1a\n this is not really hdf5")
    mismatched = tiny_episode(5, 3, 3, "mm")
    mismatched["action"] = mismatched["action"][:4]
    write_hdf5(folder / "mismatched.hdf5", mismatched)
    write_hdf5(folder / "no_qpos.hdf5", tiny_episode(3, 4, 3, "nq"), drop=("observations/qpos",))
    nan = tiny_episode(3, 5, 3, "nan")
    nan["state"][2, 1] = np.nan
    write_hdf5(folder / "has_nan.h5", nan)
    return folder


def test_good_files_convert_and_bad_ones_are_reported(hdf5_dir, tmp_path, capsys):
    import tensorflow_datasets as tfds

    status = main(["--input", str(hdf5_dir), "--output", str(tmp_path), "--name", "act"])
    out = capsys.readouterr().out
    assert status == 0
    assert "converted 3 episode(s), skipped 4" in out
    assert "SKIPPED corrupt.hdf5: OSError" in out
    assert "SKIPPED mismatched.hdf5: EpisodeError" in out and "action has 4 steps, expected 5" in out
    assert "SKIPPED no_qpos.hdf5: HDF5LayoutError" in out and "missing HDF5 key /observations/qpos" in out
    assert "SKIPPED has_nan.h5: EpisodeError" in out and "state contains NaN" in out

    assert os.listdir(tmp_path) == ["act"]  # no staging folder left
    builder = tfds.builder_from_directory(str(tmp_path / "act" / "1.0.0"))
    assert builder.info.splits["train"].num_examples == 3
    episodes = list(builder.as_dataset(split="train"))
    lengths = [len(list(e["steps"])) for e in episodes]
    assert lengths == [4, 3, 5]
    steps = list(episodes[0]["steps"])
    source = tiny_episode(4, 0, 3, "e0")
    np.testing.assert_array_equal(steps[2]["observation"]["image_wrist"].numpy(), source["images"]["wrist"][2])
    np.testing.assert_array_equal(steps[2]["observation"]["point_cloud"].numpy(), source["point_cloud"][2][:20])
    assert steps[0]["language_instruction"].numpy().decode() == "task of e0"
    assert steps[3]["reasoning"].numpy().decode() == "e0 step 3"
    # Back-projected from depth 0.5 everywhere: one point per pixel on the plane z = 0.5.
    cloud = list(episodes[1]["steps"])[0]["observation"]["point_cloud"].numpy()
    assert cloud.shape == (IMAGE_SIZE[0] * IMAGE_SIZE[1], 3)
    np.testing.assert_allclose(cloud[:, 2], 0.5)
    # Compressed (PNG bytes) images decode to the originals.
    third = list(episodes[2]["steps"])[4]["observation"]["image_top"].numpy()
    np.testing.assert_array_equal(third, tiny_episode(5, 2, 3, "e2")["images"]["top"][4])


def test_nothing_written_when_no_file_converts(tmp_path):
    bad = tmp_path / "in"
    bad.mkdir()
    (bad / "x.hdf5").write_bytes(b"garbage")
    out = tmp_path / "out"
    report = convert_folder(str(bad), str(out), "none", progress=False)
    assert report.dataset_dir is None and report.converted == []
    assert [os.path.basename(p) for p, _ in report.skipped] == ["x.hdf5"]
    assert not out.exists() or os.listdir(out) == []
    assert main(["--input", str(bad), "--output", str(out)]) == 1


def test_strict_fails_on_skipped_files(hdf5_dir, tmp_path):
    assert main(["--input", str(hdf5_dir), "--output", str(tmp_path), "--strict", "--point-dim", "3"]) == 1


def test_existing_dataset_needs_overwrite(hdf5_dir, tmp_path, capsys):
    args = ["--input", str(hdf5_dir), "--output", str(tmp_path), "--name", "twice"]
    assert main(args) == 0
    assert main(args) == 2
    assert "twice/1.0.0 exists; pass --overwrite" in capsys.readouterr().err
    assert main(args + ["--overwrite"]) == 0


def test_missing_input_folder_is_an_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a folder"):
        convert_folder(str(tmp_path / "nope"), str(tmp_path), "x")


def test_an_odd_first_file_is_skipped_and_the_majority_schema_kept(tmp_path, capsys):
    folder = tmp_path / "in"
    folder.mkdir()
    odd = tiny_episode(3, 7, 3, "odd")  # the wrist camera dropped below
    for index in range(3):
        write_hdf5(folder / f"b_{index}.hdf5", tiny_episode(3 + index, 10 + index, 3, f"g{index}"))
    write_hdf5(folder / "a_odd.hdf5", odd, drop=("observations/images/wrist",))
    status = main(["--input", str(folder), "--output", str(tmp_path / "out"), "--name", "mixed"])
    out = capsys.readouterr().out
    assert status == 0
    assert "converted 3 episode(s), skipped 1" in out
    assert "schema: cameras ['top', 'wrist'] 8x10, state 4, action 3, point_dim 3" in out
    assert ("SKIPPED a_odd.hdf5: schema differs from the majority (3 of 4 episodes): "
            "cameras ('top',) vs ('top', 'wrist')") in out


def test_strict_writes_nothing_when_a_file_is_skipped(hdf5_dir, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["--input", str(hdf5_dir), "--output", str(out), "--name", "s", "--strict"]) == 1
    assert "--strict: episodes were skipped, so nothing was written" in capsys.readouterr().out
    assert not out.exists() or os.listdir(out) == []


def test_strict_writes_nothing_when_an_episode_fails_validation(tmp_path):
    folder = tmp_path / "in"
    folder.mkdir()
    write_hdf5(folder / "a.hdf5", tiny_episode(3, 0, 3, "a"))
    nan = tiny_episode(3, 1, 3, "b")
    nan["action"][1, 0] = np.inf  # the schema agrees: only loading the episode finds it
    write_hdf5(folder / "b.hdf5", nan)
    report = convert_folder(str(folder), str(tmp_path / "out"), "v", progress=False, strict=True)
    assert report.dataset_dir is None and report.strict_refused and report.converted == []
    assert [os.path.basename(p) for p, _ in report.skipped] == ["b.hdf5"]
    assert os.listdir(tmp_path / "out") == []  # staging removed too


def test_stale_staging_of_killed_conversions_is_removed(hdf5_dir, tmp_path):
    import subprocess

    out = tmp_path / "out"
    out.mkdir()
    dead = subprocess.Popen(["true"])
    dead.wait()
    stale = out / f".clean-1.0.0.staging-{dead.pid}-k1ll3d"
    (stale / "clean" / "1.0.0").mkdir(parents=True)
    running = out / f".clean-1.0.0.staging-{os.getpid()}-al1ve"  # a conversion still running
    running.mkdir()
    other = out / f".other-1.0.0.staging-{dead.pid}-x"  # another dataset's: not this run's business
    other.mkdir()
    unrelated = out / ".clean-notes"
    unrelated.mkdir()
    assert main(["--input", str(hdf5_dir), "--output", str(out), "--name", "clean"]) == 0
    assert sorted(os.listdir(out)) == sorted(["clean", running.name, other.name, unrelated.name])


def test_an_input_folder_without_episodes_says_where_they_are(tmp_path, capsys):
    inner = tmp_path / "session" / "episodes"
    inner.mkdir(parents=True)
    write_hdf5(inner / "episode_0.hdf5", tiny_episode(3, 0, 3, "e0"))
    assert main(["--input", str(tmp_path / "session"), "--output", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert f"holds no *.hdf5 or *.h5 files; folders below it that do: ['{inner}']" in err
