"""Test setup: 8 virtual CPU devices for the multi-device tests, and small shared models."""

import atexit
import os
import shutil
import tempfile

from command_helpers import FAST_COMPILE_XLA_FLAGS  # noqa: E402  (imports neither jax nor the package)
from spawned_worker import SpawnedWorker  # noqa: E402  (neither does this)

# Must happen before jax is imported anywhere. The tests' programs are tiny, so most of their time is XLA:CPU
# compiling: LLVM's optimisation of the generated kernels is skipped (FAST_COMPILE_XLA_FLAGS), as a CPU dry run
# does: the HLO programs stay as they are (fast math stays off), and a compile takes about a third less.
os.environ.setdefault("XLA_FLAGS", " ".join(["--xla_force_host_platform_device_count=8", *FAST_COMPILE_XLA_FLAGS]))
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
# MuJoCo off screen, as everywhere here: without it importing mujoco (the self-filter) loads glfw, whose
# import runs a Python program to read its library version.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("TF_ENABLE_ONEDNN_OPTS", "0")  # as the CLIs set it (core.tensorflow_env)
# The CLIs run here (often as subprocesses) enable JAX's persistent compilation cache: point it at a
# folder of this test session, never the user's cache (it also lets repeated CLI runs share compilations).
# Under pytest-xdist the workers inherit the controller's folder, so runs on different workers share it too
# (the cache is safe for concurrent processes: pointvla_jax/cli/compilation_cache.py); its creator removes it.
if not (os.environ.get("PYTEST_XDIST_WORKER") and os.environ.get("POINTVLA_JAX_CACHE_DIR")):
    _JAX_CACHE = tempfile.mkdtemp(prefix="pointvla_test_jax_cache_")
    atexit.register(shutil.rmtree, _JAX_CACHE, ignore_errors=True)
    os.environ["POINTVLA_JAX_CACHE_DIR"] = _JAX_CACHE

import functools  # noqa: E402
import re  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from pointvla_jax.models.scaledp import ScaleDP, ScaleDPConfig, init_scaledp  # noqa: E402

PYTHON_PROGRAM = re.compile(r"python[0-9.]*")


def is_python_script(word: str) -> bool:
    """A program whose `#!` line runs Python: pip's console scripts (`pointvla-train`), `./train.py`."""
    path = shutil.which(word) if os.sep not in word else word
    if not path or not os.path.isfile(path):
        return False
    try:
        with open(path, "rb") as program:
            first_line = program.readline(256)
    except OSError:
        return False
    return first_line.startswith(b"#!") and b"python" in first_line


@pytest.fixture(autouse=True)
def absl_verbosity_restored():
    """A command's main run in-process parses absl's flags, whose --verbosity default turns absl's INFO logs on
    for the rest of the worker: restored after each test, so a later test's stderr holds only its own lines."""
    from absl import logging as absl_logging

    before = absl_logging.get_verbosity()
    yield
    absl_logging.set_verbosity(before)


@pytest.fixture(autouse=True)
def normal_scheduling_kept():
    """A test may not leave the test process at real-time scheduling: a library that sets it (SVT-AV1's encoder
    does, run as root: tests/lerobot_fixture.py:scheduling_restored) would pass it on to every thread and
    process started later, and on 2 cores without real-time throttling a spinning real-time thread starves
    the rest. Restored, then the test fails by name."""
    yield
    policy, parameters = os.sched_getscheduler(0), os.sched_getparam(0)
    if policy != os.SCHED_OTHER:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        pytest.fail(f"the test left its thread at scheduling policy {policy} (SCHED_OTHER is {os.SCHED_OTHER}), "
                    f"priority {parameters.sched_priority}; restore it where it is set")


@pytest.hookimpl(wrapper=True)
def pytest_runtest_protocol(item, nextitem):
    """A test without the `e2e` mark may not start a Python program: that is what e2e means
    (docs/development.md#test-tiers), and it keeps `-m "not e2e"` fast. Checked from the test's setup
    (its fixtures, session-scoped ones included) to its teardown."""
    if item.get_closest_marker("e2e"):
        return (yield)
    start = subprocess.Popen.__init__

    def refuse_python(popen, args, *rest, **options):
        words = [args] if isinstance(args, str | bytes | os.PathLike) else list(args)
        words = [os.fsdecode(word) for word in words]
        if options.get("shell"):
            words = " ".join(words).split()
        if any(word == sys.executable or PYTHON_PROGRAM.fullmatch(os.path.basename(word)) or is_python_script(word)
               for word in words):
            pytest.fail(f"{item.nodeid} starts a Python program ({' '.join(words)[:120]}): mark it "
                        "@pytest.mark.e2e (docs/development.md#test-tiers)", pytrace=False)
        start(popen, args, *rest, **options)

    subprocess.Popen.__init__ = refuse_python
    try:
        return (yield)
    finally:
        subprocess.Popen.__init__ = start


TINY_EXPERT = dict(depth=4, width=64, num_heads=4, action_dim=14, state_dim=14, cond_dim=48, horizon=10,
                   combine_hidden_dim=96)


@functools.cache
def jitted_expert(config: ScaleDPConfig):
    """One compiled forward per config, shared by every test that uses it."""
    return jax.jit(lambda params, *args: ScaleDP(config).apply({"params": params}, *args))


@pytest.fixture(scope="session")
def tiny_config() -> ScaleDPConfig:
    return ScaleDPConfig(**TINY_EXPERT)


@pytest.fixture(scope="session")
def tiny_point_config() -> ScaleDPConfig:
    return ScaleDPConfig(**TINY_EXPERT, inject_blocks=(1, 2), point_hidden_dim=32, point_out_dim=32,
                         injector_bottleneck_dim=8)


@jax.jit
def as_pretrained(params: dict, rng: jax.Array, scale: float = 0.02) -> dict:
    """Fresh expert params with every expert leaf (not the injector) moved by normal(scale) noise.

    A stand-in for a trained expert: the adaLN-Zero init makes a fresh expert's output identically
    zero, which would hide what the injector, freezing and skip-block tests must see. One draw cut into the
    leaves: a draw per leaf shape is a sampler per shape to compile (4 s for the test expert; op by op 18 s).
    """
    expert = {name: subtree for name, subtree in params.items() if name != "injector"}
    leaves, treedef = jax.tree_util.tree_flatten(expert)
    noise = jax.random.normal(rng, (sum(leaf.size for leaf in leaves),), jnp.float32)
    offsets = np.cumsum([0] + [leaf.size for leaf in leaves])
    moved = [leaf + scale * noise[start:end].reshape(leaf.shape).astype(leaf.dtype)
             for leaf, start, end in zip(leaves, offsets[:-1], offsets[1:])]
    return {**params, **jax.tree_util.tree_unflatten(treedef, moved)}


@pytest.fixture(scope="session")
def tiny_point_params(tiny_point_config):
    """A 'pre-trained' tiny expert with a fresh (zero-output) injector."""
    return as_pretrained(init_scaledp(tiny_point_config, jax.random.PRNGKey(0)), jax.random.PRNGKey(1))


@pytest.fixture(scope="session")
def data_root(tmp_path_factory):
    """Two tiny RLDS datasets written once per session, and their source episodes.

    TensorFlow is imported here, not at the top, so only the data tests pay for it.

    Returns:
      dict: "pc" (xyz+rgb point clouds) and "flat" (2D only) → {"dir", "episodes"}.
    """
    from data_helpers import tiny_episodes, tiny_spec

    from pointvla_jax.data.pipeline import configure_tensorflow
    from pointvla_jax.data.writer import write_dataset

    configure_tensorflow(2)
    root = tmp_path_factory.mktemp("rlds")
    datasets = {}
    for name, point_dim in (("pc", 6), ("flat", 0)):
        episodes = tiny_episodes(name, point_dim)
        directory = write_dataset(episodes, str(root), tiny_spec(name, point_dim))
        datasets[name] = {"dir": directory, "episodes": {e["file_path"]: e for e in episodes}}
    return datasets


# Under pytest-xdist (`-n 2 --dist loadfile`, docs/development.md#test-tiers) a worker takes the next file when it is
# free, in collection order: the longest files go first, so that no long file starts last and keeps one worker busy
# while the other idles. Per-file times of a `-n 2` run, longest first (265 s to 22 s; AMD EPYC, 2 cores); a file
# missing from the list or out of order costs only balance, never a result. One exception: test_faults.py follows
# test_distributed.py, so that its train.py runs start once test_training.py's (the same train step) have filled
# the session's compilation cache, rather than compiling it beside them.
LONGEST_FILES_FIRST = (
    "test_training.py", "test_distributed.py", "test_faults.py", "test_eval.py", "test_parallel.py",
    "test_finetune.py", "test_sim_smoke.py", "test_sim_height_config.py", "test_sim_state.py",
    "test_remat_attention.py", "test_injector.py", "test_configs.py", "test_serve.py", "test_data_key_map.py",
    "test_qwen2_vl.py", "test_dry_run.py", "test_policy.py", "test_convert.py", "test_pointvla.py",
    "test_freeze.py", "test_lean_imports.py", "test_scaledp_init.py", "test_cli_errors.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {name: index for index, name in enumerate(LONGEST_FILES_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: a file's tests keep their order


@pytest.fixture(scope="module")
def sim():
    """call(fn, *args): `fn(*args)` in one spawned worker process per test module, for MuJoCo work (its EGL renderer
    and TensorFlow, which the data tests import here, crash in one process; tests/sim_workers.py). A call that
    takes over 600 s fails its test and its worker is killed: no call can hold the session (tests/spawned_worker.py)."""
    worker = SpawnedWorker(timeout_s=600)
    yield worker
    worker.close()
