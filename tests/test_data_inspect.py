"""The inspection CLI: text summary and a PNG of one sample."""

import pytest

from pointvla_jax.data.inspect import main


@pytest.mark.parametrize("name", ["pc", "flat"])
def test_inspect_prints_counts_and_writes_png(data_root, tmp_path, capsys, name):
    png = tmp_path / f"{name}.png"
    assert main([data_root[name]["dir"], "--episode", "2", "--step", "55", "--output", str(png)]) == 0
    out = capsys.readouterr().out
    assert "episodes: 4  steps: 72" in out
    assert "cameras: top, wrist  image: 8x10 png" in out
    assert ("points per step: min 20" in out) == (name == "pc")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_inspect_rejects_a_missing_episode_or_step_in_one_line(data_root, tmp_path, capsys):
    assert main([data_root["pc"]["dir"], "--episode", "9", "--output", str(tmp_path / "x.png")]) == 2
    assert capsys.readouterr().err.strip() == "error: --episode 9: the dataset has episodes 0..3"
    assert main([data_root["pc"]["dir"], "--step", "999", "--output", str(tmp_path / "x.png")]) == 2
    assert capsys.readouterr().err.strip().startswith("error: --step 999: episode 0 has steps 0..")
    assert not (tmp_path / "x.png").exists()


def test_wrong_directories_say_what_was_expected_and_where_it_is(data_root, tmp_path, capsys):
    import os

    from pointvla_jax.data import pipeline

    dataset = data_root["pc"]["dir"]
    root = os.path.dirname(os.path.dirname(dataset))  # the output folder, not NAME/VERSION
    assert main([root]) == 2
    err = capsys.readouterr().err
    assert "is not a dataset folder but holds datasets: use one of" in err and dataset in err
    assert main([str(tmp_path / "absent")]) == 2
    assert "does not exist; expected a dataset folder NAME/VERSION" in capsys.readouterr().err
    config = pipeline.get_data_config()
    config.datasets.main.path = os.path.dirname(dataset)  # NAME without VERSION
    with pytest.raises(FileNotFoundError, match=r"config.datasets.main.path .* holds datasets: use one of .*1\.0\.0"):
        pipeline.load_or_compute_statistics(config, str(tmp_path / "work"))
