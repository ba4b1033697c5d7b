"""The inspection CLI: text summary and a PNG of one sample."""

import re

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


def error_lines(capsys) -> list[str]:
    """stderr's own lines (TensorFlow's and absl's log lines, which an earlier in-process main may have turned
    on for the worker, are not the command's)."""
    return [line for line in capsys.readouterr().err.splitlines() if not LOG_LINE.match(line)]


LOG_LINE = re.compile(r"[IWE]\d{4} \d\d:\d\d:\d\d\.\d+ +\d+ \S+:\d+\] ")


def test_inspect_rejects_a_missing_episode_or_step_in_one_line(data_root, tmp_path, capsys):
    assert main([data_root["pc"]["dir"], "--episode", "9", "--output", str(tmp_path / "x.png")]) == 2
    assert error_lines(capsys) == ["error: --episode 9: the dataset has episodes 0..3"]
    assert main([data_root["pc"]["dir"], "--step", "999", "--output", str(tmp_path / "x.png")]) == 2
    lines = error_lines(capsys)
    assert len(lines) == 1 and lines[0].startswith("error: --step 999: episode 0 has steps 0..")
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


def _red_pixels(png) -> int:
    import numpy as np
    from PIL import Image

    image = np.asarray(Image.open(png).convert("RGB")).astype(int)
    return int(np.count_nonzero((image[..., 0] > 200) & (image[..., 1] < 110) & (image[..., 2] < 110)))


def test_inspect_draws_the_cloud_by_height_and_the_crop_box_of_depth_pipeline_json(data_root, tmp_path, capsys):
    import json
    import shutil

    import numpy as np
    from PIL import Image

    from pointvla_jax.core.cameras import DepthCamera
    from pointvla_jax.core.depth_pipeline import DepthPipeline
    from pointvla_jax.data.conversion import DEPTH_PIPELINE_FILE

    original = data_root["pc"]["dir"]
    dataset = tmp_path / "pc" / "1.0.0"
    shutil.copytree(original, dataset)
    camera = DepthCamera(name="top", width=8, height=6, fx=5.0, fy=5.0, cx=3.5, cy=2.5, depth_scale=0.001,
                         extrinsics=((1, 0, 0, 0), (0, -1, 0, 0), (0, 0, -1, 1), (0, 0, 0, 1)))
    pipeline = DepthPipeline(cameras=(camera,), crop_low=(-0.4, -0.3, -0.2), crop_high=(0.4, 0.3, 0.45),
                             num_points=32)
    (dataset / DEPTH_PIPELINE_FILE).write_text(json.dumps(pipeline.to_json()))
    pngs = {name: tmp_path / f"{name}.png" for name in ("json", "flags", "none")}
    for name, directory, flags in (
            ("json", dataset, []), ("none", original, []),
            ("flags", original, ["--crop-low", "-0.4", "-0.3", "-0.2", "--crop-high", "0.4", "0.3", "0.45"])):
        assert main([str(directory), "--episode", "1", "--step", "3", "--output", str(pngs[name]), *flags]) == 0
        out = capsys.readouterr().out
        source = {"json": str(dataset / DEPTH_PIPELINE_FILE), "flags": "--crop-low/--crop-high"}.get(name)
        assert ("crop box: low [-0.4 -0.3 -0.2] high [0.4  0.3  0.45] (from " in out) == (source is not None), out
        assert source is None or f"(from {source})" in out
    for png in pngs.values():
        image = np.asarray(Image.open(png).convert("RGB"))
        assert image.shape[0] >= 300 and image.shape[1] >= 1500  # 2 cameras, 2 cloud views, colorbar, actions
        # Not blank: the images, the viridis points and the colorbar's gradient give hundreds of colours.
        assert len(np.unique(image.reshape(-1, 3), axis=0)) > 200
    # The box (dashed red) is drawn from depth_pipeline.json exactly as from the same flags, and only then.
    assert _red_pixels(pngs["json"]) > _red_pixels(pngs["none"]) + 300
    assert pngs["json"].read_bytes() == pngs["flags"].read_bytes() != pngs["none"].read_bytes()


def test_inspect_crop_flags_are_checked_in_one_line(data_root, tmp_path, capsys):
    dataset = data_root["pc"]["dir"]
    png = tmp_path / "x.png"
    for flags, message in ((["--crop-low", "0", "0", "0"], "give both corners of the box"),
                           (["--crop-low", "0", "0", "0", "--crop-high", "1", "1", "0"], "with low < high")):
        assert main([dataset, "--output", str(png), *flags]) == 2
        lines = error_lines(capsys)
        assert len(lines) == 1 and lines[0].startswith("error: --crop-low") and message in lines[0]
    assert not png.exists()
