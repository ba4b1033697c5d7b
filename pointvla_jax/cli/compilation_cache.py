"""JAX's persistent compilation cache for the command-line tools.

Every CLI (train.py, eval.py, `python -m pointvla_jax.serve`) calls
`enable_compilation_cache()` before it compiles anything: a second start with the
same shapes and flags loads its executables from disk instead of compiling them.

Where the cache lives, first match wins:
  1. the `cache_dir` argument,
  2. $POINTVLA_JAX_CACHE_DIR (the value "off" disables the cache),
  3. $XDG_CACHE_HOME/pointvla_jax/jax_cache,
  4. ~/.cache/pointvla_jax/jax_cache.

Concurrent runs: jax 0.10 writes an entry with a plain `write_bytes` and, when the
cache size is unbounded, reads it without a lock, so a process can read an entry
another is still writing (jax then warns and compiles again). A size bound turns on
jax's LRU eviction, which reads and writes every entry under a `filelock` lock on
the cache folder: safe for several trainings, evaluations and servers at once.
This module therefore always sets a bound (`max_size_bytes`).
"""

from __future__ import annotations

import logging
import os

CACHE_DIR_ENV = "POINTVLA_JAX_CACHE_DIR"
DISABLED = "off"
DEFAULT_MAX_SIZE_BYTES = 8 << 30
# Compilations shorter than this are not written: XLA CPU compiles small
# eager ops in milliseconds, and a file per op would cost more than it saves.
DEFAULT_MIN_COMPILE_TIME_SECS = 0.1

logger = logging.getLogger(__name__)


def default_cache_dir(environ=None) -> str | None:
    """The cache folder the environment asks for (see the module doc), or None when it is "off"."""
    environ = os.environ if environ is None else environ
    explicit = environ.get(CACHE_DIR_ENV, "")
    if explicit:
        return None if explicit.strip().lower() == DISABLED else os.path.expanduser(explicit)
    base = environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "pointvla_jax", "jax_cache")


def enable_compilation_cache(
    cache_dir: str | None = None,
    *,
    min_compile_time_secs: float = DEFAULT_MIN_COMPILE_TIME_SECS,
    max_size_bytes: int = DEFAULT_MAX_SIZE_BYTES,
) -> str | None:
    """Turns on JAX's persistent compilation cache; call it before the first compilation.

    Args:
      cache_dir: the cache folder; None takes `default_cache_dir()` (which may be off).
      min_compile_time_secs: compilations faster than this are not cached.
      max_size_bytes: the cache's size bound; least recently used entries go first.
        Must be > 0: the bound is what makes concurrent use safe (module doc).
    Returns:
      the cache folder in use, or None when the environment turned the cache off.
    Raises:
      ValueError: a bad bound, or a cache folder that cannot be created or written.
    """
    if max_size_bytes <= 0:
        raise ValueError(f"max_size_bytes must be > 0 (the bound makes concurrent runs safe), got {max_size_bytes}")
    if min_compile_time_secs < 0:
        raise ValueError(f"min_compile_time_secs must be >= 0, got {min_compile_time_secs}")
    cache_dir = default_cache_dir() if cache_dir is None else os.path.expanduser(cache_dir)
    if cache_dir is None:
        logger.info("persistent compilation cache off (%s=%s)", CACHE_DIR_ENV, DISABLED)
        return None
    try:
        os.makedirs(cache_dir, exist_ok=True)
    except OSError as e:
        raise ValueError(f"compilation cache folder {cache_dir!r} cannot be created ({e}); set {CACHE_DIR_ENV} "
                         f"to a writable folder or to {DISABLED!r}") from e
    if not os.access(cache_dir, os.W_OK):
        raise ValueError(f"compilation cache folder {cache_dir!r} is not writable; set {CACHE_DIR_ENV} "
                         f"to a writable folder or to {DISABLED!r}")
    import jax

    jax.config.update("jax_compilation_cache_dir", cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_time_secs))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    jax.config.update("jax_compilation_cache_max_size", int(max_size_bytes))
    # On by default and documented: a line at every start would only repeat the README.
    logger.debug("persistent compilation cache in %s", cache_dir)
    return cache_dir
