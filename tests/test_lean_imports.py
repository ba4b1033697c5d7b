"""The policy server and closed-loop evaluation start without TensorFlow, torch or transformers.

Each of them costs seconds of every start where it is installed (transformers imports torch), and
TensorFlow beside MuJoCo's EGL renderer crashes. Both CLIs run here as users run them, on the sim
experiment's shipped export, under `python -X importtime`, which lists every module the process
imports, at start or later (so an import during the first action counts too).
"""

import os
import signal
import subprocess
import sys
import time

import pytest
from command_helpers import REPO, xla_flags

pytestmark = pytest.mark.e2e  # both start a CLI as users do, under python -X importtime

HEAVY = {"tensorflow", "torch", "transformers"}
EXPORT = os.path.join(REPO, "experiments", "sim", "export_2d")
READY = "policy compiled"


def imported_packages(importtime_log: str) -> set[str]:
    """The top-level packages of the `import time: self | cumulative | module` lines of `python -X importtime`."""
    return {line.rsplit("|", 1)[1].strip().split(".")[0] for line in importtime_log.splitlines()
            if line.startswith("import time:") and line.count("|") == 2}


def cli_env() -> dict:
    """One CPU device, the tests' fast compiles and the session's compilation cache: what a process imports does not
    depend on them."""
    return {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": REPO, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
            "XLA_FLAGS": xla_flags()}


def test_closed_loop_eval_imports_neither_tensorflow_torch_nor_transformers(tmp_path):
    run = subprocess.run(
        [sys.executable, "-X", "importtime", "eval.py", "--config", os.path.join(REPO, "configs", "sim_2d.py"),
         f"--config.checkpoint={EXPORT}", f"--config.output_dir={tmp_path / 'eval'}", "--config.num_episodes=1",
         "--config.eval.sim.tasks=('transfer_cube',)", "--config.eval.sim.variants=('standard',)",
         "--config.eval.sim.max_steps=5"],
        capture_output=True, text=True, env=cli_env(), cwd=REPO, timeout=600)
    assert run.returncode == 0, run.stderr[-4000:]
    assert (tmp_path / "eval" / "sim.json").is_file()
    imported = imported_packages(run.stderr)
    assert {"jax", "tokenizers", "mujoco"} <= imported  # the listing is read: the model, processor and sim are there
    assert not imported & HEAVY, f"eval.py (closed loop) imported {sorted(imported & HEAVY)}"


def test_policy_server_imports_neither_tensorflow_torch_nor_transformers(tmp_path):
    log_path = tmp_path / "server.log"
    with open(log_path, "w") as log:
        server = subprocess.Popen([sys.executable, "-X", "importtime", "-m", "pointvla_jax.serve", "--checkpoint",
                                   EXPORT, "--port", "0", "--host", "127.0.0.1"],
                                  stdout=log, stderr=subprocess.STDOUT, env=cli_env(), cwd=REPO)
    try:
        deadline = time.monotonic() + 300
        while READY not in log_path.read_text():  # it has loaded the export and sampled one action chunk
            assert server.poll() is None, log_path.read_text()[-4000:]
            assert time.monotonic() < deadline, f"no {READY!r} line in 300 s"
            time.sleep(0.5)
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(timeout=60)
    imported = imported_packages(log_path.read_text())
    assert {"jax", "tokenizers", "websockets"} <= imported
    assert not imported & HEAVY, f"the policy server imported {sorted(imported & HEAVY)}"
