"""Test setup: 8 virtual CPU devices for the multi-device tests, and small shared models."""

import atexit
import os
import shutil
import tempfile

# Must happen before jax is imported anywhere.
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=8")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
os.environ.setdefault("TF_ENABLE_ONEDNN_OPTS", "0")  # as the CLIs set it (core.tensorflow_env)
# The CLIs run here (often as subprocesses) enable JAX's persistent compilation cache: point it at a
# folder of this test session, never the user's cache (it also lets repeated CLI runs share compilations).
_JAX_CACHE = tempfile.mkdtemp(prefix="pointvla_test_jax_cache_")
atexit.register(shutil.rmtree, _JAX_CACHE, ignore_errors=True)
os.environ["POINTVLA_JAX_CACHE_DIR"] = _JAX_CACHE

import functools  # noqa: E402

import jax  # noqa: E402
import pytest  # noqa: E402

from pointvla_jax.models.scaledp import ScaleDP, ScaleDPConfig, init_scaledp  # noqa: E402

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


def as_pretrained(params: dict, rng: jax.Array, scale: float = 0.02) -> dict:
    """Fresh expert params with every expert leaf (not the injector) moved by normal(scale) noise.

    A stand-in for a trained expert: the adaLN-Zero init makes a fresh expert's output identically
    zero, which would hide what the injector, freezing and skip-block tests must see.
    """
    expert = {name: subtree for name, subtree in params.items() if name != "injector"}
    leaves, treedef = jax.tree_util.tree_flatten(expert)
    keys = jax.random.split(rng, len(leaves))
    moved = [leaf + scale * jax.random.normal(key, leaf.shape, leaf.dtype) for leaf, key in zip(leaves, keys)]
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
