"""CI smoke test of the sim experiment's commands: scripted demos → train.py → one closed-loop episode, and the
demos' RLDS dataset as make_demos writes it.

configs/sim_2d.py:smoke is the fast sim config shrunk to CI size; this checks the commands of
experiments/sim/README.md run end to end on it (~50 s on 2 lightly loaded cores), not that the policy
succeeds.
Every step runs in its own process, as the commands do (MuJoCo and TensorFlow never share one).
"""

import json
import os

import pytest
from command_helpers import REPO, command_runner

pytestmark = pytest.mark.e2e  # make_demos, train.py and eval.py as a user runs them

SMOKE = os.path.join(REPO, "configs", "sim_2d.py") + ":smoke"


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    """One scripted TransferCube demo written by make_demos, the top camera at 48x64 and 256 points: its folder."""
    root = tmp_path_factory.mktemp("sim_smoke")
    command_runner(root)("-m", "pointvla_jax.sim.make_demos", "--tasks", "transfer_cube", "--episodes-per-task", "1",
                         "--output", str(root), "--name", "demos", "--cameras", "top", "--image-size", "48", "64",
                         "--num-points", "256", "--robot-filter", "none")  # configs/sim_2d.py's clouds
    return root / "demos" / "1.0.0"


def test_make_demos_writes_a_loadable_rlds_dataset(demos):
    summary = json.loads((demos / "demos_summary.json").read_text())
    assert summary["tasks"]["transfer_cube"]["success_rate"] == 1.0

    import tensorflow_datasets as tfds

    episodes = list(tfds.builder_from_directory(str(demos)).as_dataset(split="train"))
    assert len(episodes) == 1
    steps = list(episodes[0]["steps"].as_numpy_iterator())
    assert len(steps) == 400 and steps[0]["is_first"] and steps[-1]["is_last"]
    first = steps[0]
    assert first["observation"]["image_top"].shape == (48, 64, 3)
    cloud = first["observation"]["point_cloud"]
    assert cloud.shape[1] == 3 and 0 < len(cloud) <= 256  # as many as the crop holds, up to the 256 asked for
    assert first["observation"]["state"].shape == (14,) and first["action"].shape == (14,)
    assert first["language_instruction"].decode().startswith("Pick up the red cube")
    assert episodes[0]["episode_metadata"]["file_path"].numpy().decode() == "sim://transfer_cube/standard/seed=0"


def test_demos_train_and_one_closed_loop_episode(tmp_path, demos):
    run = command_runner(tmp_path)
    run("train.py", "--config", SMOKE, f"--config.workdir={tmp_path / 'train'}",
        f"--config.data.datasets.main.path={demos}")
    export = tmp_path / "train" / "export"
    run("eval.py", "--config", SMOKE, f"--config.checkpoint={export}", f"--config.output_dir={tmp_path / 'eval'}")

    result = json.loads((tmp_path / "eval" / "sim.json").read_text())
    assert result["complete"] and not result["uses_point_cloud"]
    assert list(result["scenes"]) == ["transfer_cube/standard"]
    episode, = result["scenes"]["transfer_cube/standard"]["episodes"]
    assert episode["length"] == 20 and episode["num_queries"] == 2  # 20 steps, 10 executed per chunk
    assert 0 <= episode["stages_completed"] <= 4


@pytest.mark.parametrize("config, export, scene", [
    ("sim_2d.py", "export_2d", "standard"), ("sim_pointvla.py", "export_pointvla", "standard"),
    ("sim_height.py", "export_height_pointvla", None)])
def test_shipped_export_runs_in_closed_loop(tmp_path, config, export, scene):
    """experiments/sim/README.md's exports load and act through eval.py with their configs, as shipped (`scene`
    None: the config's own scene; the height export in its height family, its cloud cropped of the arms)."""
    run = command_runner(tmp_path)
    scene_override = [] if scene is None else [f"--config.eval.sim.variants=('{scene}',)"]
    run("eval.py", "--config", os.path.join(REPO, "configs", config),
        f"--config.checkpoint={os.path.join(REPO, 'experiments', 'sim', export)}",
        f"--config.output_dir={tmp_path / 'eval'}", "--config.num_episodes=1", "--config.eval.sim.max_steps=30",
        *scene_override)
    result = json.loads((tmp_path / "eval" / "sim.json").read_text())
    assert result["complete"] and result["uses_point_cloud"] == (export != "export_2d")
    (name, scene_result), = result["scenes"].items()
    if scene:
        assert name == f"transfer_cube/{scene}"
    else:
        assert name.startswith("transfer_cube/height_0-200mm")
    episode, = scene_result["episodes"]
    assert episode["length"] == 30 and episode["num_queries"] == 2  # 25 actions executed per chunk
    if scene is None:
        assert episode["seed"] == 4_300_000 and abs(episode["platform_height"] - 0.1) <= 0.005  # mode seed % 3
