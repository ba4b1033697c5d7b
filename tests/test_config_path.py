"""Console scripts load config files that import their siblings, from any working folder."""

import os
import subprocess
import sys

import pytest
from command_helpers import REPO

from pointvla_jax.cli.config_path import add_config_package_to_path, config_file_arg


def test_config_file_arg_reads_both_flag_forms_and_drops_the_options():
    assert config_file_arg(["prog", "--config", "configs/sim_2d.py:state"]) == "configs/sim_2d.py"
    assert config_file_arg(["prog", "--config=/x/configs/pointvla.py:CKPT,lora", "--config.seed=1"]) == \
        "/x/configs/pointvla.py"
    assert config_file_arg(["prog", "--config.seed=1"]) is None
    assert config_file_arg(["prog", "--config"]) is None


def test_the_parent_of_the_config_folder_goes_first_once():
    path = ["/elsewhere"]
    root = add_config_package_to_path(["prog", f"--config={REPO}/configs/tiny.py"], path)
    assert root == REPO and path == [REPO, "/elsewhere"]
    add_config_package_to_path(["prog", "--config", f"{REPO}/configs/tiny.py"], path)
    assert path == [REPO, "/elsewhere"]


@pytest.mark.e2e
def test_the_console_script_loads_a_project_config_from_another_folder(tmp_path):
    """`pointvla-train` (pip's entry point, not `python train.py`) reads configs/tiny.py, which imports configs."""
    script = os.path.join(os.path.dirname(sys.executable), "pointvla-train")
    assert os.path.isfile(script), "pip install -e . puts pointvla-train beside the interpreter"
    # This checkout's package and nothing else of it (the editable install may point at another checkout):
    # `configs` is then found only through the config file's own path.
    package_only = tmp_path / "package_only"
    package_only.mkdir()
    (package_only / "pointvla_jax").symlink_to(os.path.join(REPO, "pointvla_jax"))
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(package_only)}
    result = subprocess.run([script, "--config", os.path.join(REPO, "configs", "tiny.py"), "--config.num_steps=0",
                             f"--config.workdir={tmp_path / 'run'}"],
                            capture_output=True, text=True, cwd=tmp_path, env=env, timeout=120)
    # The config loaded and was checked: the one line of a bad value, not an import error.
    assert "bad config: config.num_steps=0" in result.stderr, result.stderr[-2000:]
    assert "ModuleNotFoundError" not in result.stderr
