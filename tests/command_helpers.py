"""Running the project's commands (make_demos, train.py, eval.py) as a user would, each in a process of its own
(MuJoCo and TensorFlow never share one), for the end-to-end smoke tests."""

import os
import subprocess
import sys

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def command_runner(tmp_path):
    """run(*args): `python ARGS...` from the repository root on CPU, with a compilation cache under `tmp_path`;
    fails the test with the command's stderr tail when it exits non-zero."""
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(tmp_path / "jax_cache"), "JAX_PLATFORMS": "cpu",
           "PYTHONPATH": REPO, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    env.pop("XLA_FLAGS", None)

    def run(*args):
        done = subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env, cwd=REPO, timeout=600)
        assert done.returncode == 0, done.stderr[-4000:]

    return run
