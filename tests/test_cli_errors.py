"""Errors a user can fix, given to the CLIs: one line saying what is wrong, exit 1, no traceback.

Each case is a subprocess stopped before any model is built (an interpreter start and the imports).
"""

import json
import os
import subprocess
import sys

import pytest

from pointvla_jax.data.synthetic import write_synthetic_dataset

pytestmark = pytest.mark.e2e  # every case starts a CLI

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = os.path.join(REPO, "configs", "tiny.py")


def _run(*args, devices: int = 1) -> subprocess.CompletedProcess:
    env = {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        "PYTHONPATH": REPO,
        "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}",
    }
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env, cwd=REPO, timeout=300)


def _one_line_error(result: subprocess.CompletedProcess) -> str:
    assert result.returncode == 1, result.stderr[-4000:]
    assert "Traceback" not in result.stderr, result.stderr[-4000:]
    # absl's INFO line about the compilation cache may come first; the error is the last line, alone.
    return result.stderr.strip().splitlines()[-1]


@pytest.mark.parametrize(
    "script, args, expected",
    [
        (
            "train.py",
            ["--config", TINY, "--config.optimizer.learning_rat=1"],
            "train.py: bad config: no config key 'learning_rat' (in --config.optimizer.learning_rat)",
        ),
        (
            "train.py",
            ["--config", "configs/no_such_config.py"],
            "train.py: bad config: cannot load the config file: [Errno 2] No such file or directory",
        ),
        (
            "eval.py",
            ["--config", TINY, "--config.eval.nonsense=1"],
            "eval.py: bad config: no config key 'nonsense' (in --config.eval.nonsense)",
        ),
        ("eval.py", ["--config", "configs/no_such_config.py"], "eval.py: bad config: cannot load the config file"),
    ],
)
def test_config_typos_and_missing_files(script, args, expected):
    assert expected in _one_line_error(_run(script, *args))


def test_batch_that_does_not_split_over_the_devices(tmp_path):
    dataset = write_synthetic_dataset(str(tmp_path / "data"), num_episodes=2, steps=8, num_points=16)
    result = _run(
        "train.py",
        "--config",
        TINY,
        f"--config.workdir={tmp_path / 'w'}",
        f"--config.data.datasets.main.path={dataset}",
        "--config.batch_size=3",
        devices=2,
    )
    line = _one_line_error(result)
    assert line.startswith("error: ") and "batch_size" in line and "2" in line and "--verbose" in line


def test_a_training_workdir_given_as_the_export_names_its_export(tmp_path):
    workdir = tmp_path / "w"
    (workdir / "checkpoints" / "3").mkdir(parents=True)
    (workdir / "processor").mkdir()
    (workdir / "config.json").write_text(json.dumps({"model": {}, "num_steps": 3}))
    (workdir / "dataset_statistics.json").write_text("{}")
    line = _one_line_error(
        _run("eval.py", "--config", TINY, f"--config.checkpoint={workdir}", f"--config.output_dir={tmp_path / 'out'}")
    )
    assert f"{workdir} is not a checkpoint; it looks like a training workdir" in line
    assert "convert" not in line  # not the hint for a DexVLA checkpoint
