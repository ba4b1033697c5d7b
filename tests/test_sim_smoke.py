"""CI smoke test of the sim experiment's commands: scripted demos → train.py → one closed-loop episode.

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


def test_demos_train_and_one_closed_loop_episode(tmp_path):
    run = command_runner(tmp_path)
    run("-m", "pointvla_jax.sim.make_demos", "--tasks", "transfer_cube", "--episodes-per-task", "1",
        "--output", str(tmp_path), "--name", "demos", "--cameras", "top", "--image-size", "48", "64",
        "--num-points", "256")
    run("train.py", "--config", SMOKE, f"--config.workdir={tmp_path / 'train'}",
        f"--config.data.datasets.main.path={tmp_path / 'demos' / '1.0.0'}")
    export = tmp_path / "train" / "export"
    run("eval.py", "--config", SMOKE, f"--config.checkpoint={export}", f"--config.output_dir={tmp_path / 'eval'}")

    result = json.loads((tmp_path / "eval" / "sim.json").read_text())
    assert result["complete"] and not result["uses_point_cloud"]
    assert list(result["scenes"]) == ["transfer_cube/standard"]
    episode, = result["scenes"]["transfer_cube/standard"]["episodes"]
    assert episode["length"] == 20 and episode["num_queries"] == 2  # 20 steps, 10 executed per chunk
    assert 0 <= episode["stages_completed"] <= 4


@pytest.mark.parametrize("config, export", [("sim_2d.py", "export_2d"), ("sim_pointvla.py", "export_pointvla")])
def test_shipped_export_runs_in_closed_loop(tmp_path, config, export):
    """experiments/sim/README.md's exports load and act through eval.py with their configs, as shipped."""
    run = command_runner(tmp_path)
    run("eval.py", "--config", os.path.join(REPO, "configs", config),
        f"--config.checkpoint={os.path.join(REPO, 'experiments', 'sim', export)}",
        f"--config.output_dir={tmp_path / 'eval'}", "--config.num_episodes=1", "--config.eval.sim.max_steps=30",
        "--config.eval.sim.variants=('standard',)")
    result = json.loads((tmp_path / "eval" / "sim.json").read_text())
    assert result["complete"] and result["uses_point_cloud"] == (export == "export_pointvla")
    episode, = result["scenes"]["transfer_cube/standard"]["episodes"]
    assert episode["length"] == 30 and episode["num_queries"] == 2  # 25 actions executed per chunk
