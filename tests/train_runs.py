"""train.py in a subprocess, as the end-to-end and fault tests run it: tiny config, one CPU device by default.

Every run gets the tiny config with batch 4, a log line per step and the 2D expert
(no injector), made smaller still (`SMALL_MODEL`: one LM layer, a 2-block expert; what these tests check of a run
does not depend on depth, and a run's compiles are most of its time), plus the caller's overrides (later ones win).
"""

import os
import subprocess
import sys

from command_helpers import xla_flags

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SMALL_MODEL = ("--config.model.vlm.text.num_hidden_layers=1", "--config.model.expert.depth=2")


def subprocess_env(devices: int = 1, **extra: str) -> dict:
    """The environment of a run on `devices` virtual CPU devices.

    The compilation cache is the test session's ($POINTVLA_JAX_CACHE_DIR, set by conftest.py),
    so every run of the session shares compilations.
    """
    env = {**os.environ, "JAX_PLATFORMS": "cpu", **extra}
    env["XLA_FLAGS"] = xla_flags(devices)  # one CPU device unless asked, as a user's laptop
    return env


def run_train(workdir, dataset: str, *overrides: str, env: dict, script: str = "train.py", prefix=(),
              timeout: int = 900) -> subprocess.CompletedProcess:
    """`[prefix...] python SCRIPT --config configs/tiny.py ...` with stdout and stderr captured."""
    args = [*prefix, sys.executable, os.path.join(REPO, script), "--config", os.path.join(REPO, "configs", "tiny.py"),
            f"--config.workdir={workdir}", f"--config.data.datasets.main.path={dataset}", "--config.batch_size=4",
            "--config.log_every=1", "--config.model.expert.inject_blocks=()", *SMALL_MODEL, *overrides]
    return subprocess.run(args, capture_output=True, text=True, env=env, cwd=REPO, timeout=timeout)
