"""The CLIs' persistent compilation cache: where it lives, and a second process loading from it."""

import os
import subprocess
import sys
import textwrap

import pytest

from pointvla_jax.cli.compilation_cache import default_cache_dir, enable_compilation_cache

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# One jitted function; prints how many executables the persistent cache served.
PROGRAM = textwrap.dedent("""
    import sys
    import jax
    import jax.numpy as jnp
    from jax import monitoring
    from pointvla_jax.cli.compilation_cache import enable_compilation_cache

    hits = []
    monitoring.register_event_listener(lambda event, **kw: hits.append(event)
                                       if event == "/jax/compilation_cache/cache_hits" else None)
    print("dir", enable_compilation_cache(sys.argv[1], min_compile_time_secs=0.0))
    print("value", float(jax.jit(lambda x: jnp.sin(x) @ x.T)(jnp.ones((8, 8))).sum()))
    print("hits", len(hits))
""")


def test_default_cache_dir_follows_the_environment(tmp_path):
    home = os.path.expanduser("~")
    assert default_cache_dir({}) == os.path.join(home, ".cache", "pointvla_jax", "jax_cache")
    assert default_cache_dir({"XDG_CACHE_HOME": "/x"}) == "/x/pointvla_jax/jax_cache"
    assert default_cache_dir({"XDG_CACHE_HOME": "/x", "POINTVLA_JAX_CACHE_DIR": str(tmp_path)}) == str(tmp_path)
    assert default_cache_dir({"POINTVLA_JAX_CACHE_DIR": "off"}) is None


@pytest.mark.e2e
def test_a_second_process_loads_from_the_cache(tmp_path):
    cache = tmp_path / "jax_cache"
    env = {**os.environ, "PYTHONPATH": REPO, "XLA_FLAGS": ""}

    def run():
        result = subprocess.run([sys.executable, "-c", PROGRAM, str(cache)], capture_output=True, text=True,
                                env=env, timeout=120, check=False)
        assert result.returncode == 0, result.stderr
        return dict(line.split(" ", 1) for line in result.stdout.splitlines())

    first = run()
    assert first["dir"] == str(cache) and first["hits"] == "0"
    assert any(cache.iterdir()), "the first run wrote no cache entry"
    second = run()
    assert second["value"] == first["value"] and int(second["hits"]) >= 1


def test_bad_settings_raise(tmp_path):
    with pytest.raises(ValueError, match="max_size_bytes must be > 0"):
        enable_compilation_cache(str(tmp_path), max_size_bytes=0)
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    with pytest.raises(ValueError, match="cannot be created.*POINTVLA_JAX_CACHE_DIR"):
        enable_compilation_cache(str(blocker / "cache"))
