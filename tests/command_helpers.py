"""Running the project's commands (make_demos, train.py, eval.py) as a user would, each in a process of its own
(MuJoCo and TensorFlow never share one), for the end-to-end smoke tests."""

import os
import subprocess
import sys

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# The tests' XLA:CPU flags (tests/conftest.py): skip LLVM's optimisation of the generated kernels, which is most of
# a tiny program's compile, as a CPU dry run does (pointvla_jax/training/dry_run_flags.py), and emit fusions with
# XLA:CPU's older elemental emitters rather than its MLIR fusion emitters (a tiny train step compiles in 2.9 s
# instead of 6.4 s on the 2-core AMD EPYC). The latter fuses a little less (1,238 fusions against 1,499 in that
# step), so two programs may round differently: tests compare separate programs within float32 tolerances.
FAST_COMPILE_XLA_FLAGS = ("--xla_backend_optimization_level=0", "--xla_llvm_disable_expensive_passes=true",
                          "--xla_cpu_use_fusion_emitters=false")


def xla_flags(devices: int = 1) -> str:
    """XLA_FLAGS of a test's subprocess: `devices` virtual CPU devices (1: as a user's laptop), compiled fast."""
    count = [f"--xla_force_host_platform_device_count={devices}"] if devices > 1 else []
    return " ".join([*count, *FAST_COMPILE_XLA_FLAGS])


def command_runner(tmp_path):
    """run(*args): `python ARGS...` from the repository root on CPU, with a compilation cache under `tmp_path`;
    fails the test with the command's stderr tail when it exits non-zero."""
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(tmp_path / "jax_cache"), "JAX_PLATFORMS": "cpu",
           "PYTHONPATH": REPO, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    env["XLA_FLAGS"] = xla_flags()

    def run(*args):
        done = subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env, cwd=REPO, timeout=600)
        assert done.returncode == 0, done.stderr[-4000:]

    return run
