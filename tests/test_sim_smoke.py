"""CI smoke test of the sim experiment's commands: scripted demos → train.py → one closed-loop episode.

configs/sim_2d.py:smoke is the fast sim config shrunk to CI size; this checks the commands of
docs/sim_experiment.md run end to end on it (~50 s on 2 lightly loaded cores), not that the policy
succeeds.
Every step runs in its own process, as the commands do (MuJoCo and TensorFlow never share one).
"""

import json
import os
import subprocess
import sys

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SMOKE = os.path.join(REPO, "configs", "sim_2d.py") + ":smoke"


def test_demos_train_and_one_closed_loop_episode(tmp_path):
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(tmp_path / "jax_cache"), "JAX_PLATFORMS": "cpu",
           "PYTHONPATH": REPO, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    env.pop("XLA_FLAGS", None)

    def run(*args):
        done = subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env, cwd=REPO, timeout=600)
        assert done.returncode == 0, done.stderr[-4000:]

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
