"""JAX's persistent compilation cache: a later process loads a program compiled before instead of
compiling it again (the tracker's later chunks, `generate` after its first call).

The folder is $JAXSCHUR_JAX_CACHE, else ~/.cache/jaxschur/jax. JAX keys each entry by the program,
the JAX version and the device, so a changed program or another machine simply misses.
"""

from __future__ import annotations

import contextlib
import logging
import os

import jax

log = logging.getLogger(__name__)

DEFAULT_DIR = "~/.cache/jaxschur/jax"


def cache_dir(default: str = DEFAULT_DIR) -> str:
    return os.path.expanduser(os.environ.get("JAXSCHUR_JAX_CACHE", default))


def _reset() -> None:
    """Let the next compile choose the persistent cache afresh (the first compile of a process fixes
    it). Public since JAX 0.4 (`jax.experimental.compilation_cache`); where a JAX lacks it, the
    setting applies to the next process only."""
    try:
        from jax.experimental.compilation_cache import compilation_cache

        compilation_cache.reset_cache()
    except (ImportError, AttributeError):
        log.warning("this JAX cannot reset its compilation cache: the cache setting takes effect in a new process")


def enable_compile_cache(path: str | None = None, min_compile_seconds: float | None = None) -> None:
    """Turn on the persistent cache at `path` (default `cache_dir()`), even after this process has
    compiled something. min_compile_seconds: cache only programs that took at least this long to
    compile (JAX's default 1 s; 0 keeps the many small programs a CLI call compiles)."""
    path = path or cache_dir()
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    if min_compile_seconds is not None:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_seconds))
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    _reset()


@contextlib.contextmanager
def compile_cache(path: str | None = None, min_compile_seconds: float | None = 0.0):
    """The persistent cache on inside the block (small programs too), as it was before after it; a
    no-op where a cache is already set (the caller's choice stands)."""
    if jax.config.jax_compilation_cache_dir:
        yield
        return
    old = (jax.config.jax_persistent_cache_min_compile_time_secs, jax.config.jax_persistent_cache_min_entry_size_bytes)
    enable_compile_cache(path, min_compile_seconds)
    try:
        yield
    finally:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", old[0])
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", old[1])
        disable_compile_cache()


def disable_compile_cache() -> None:
    """Turn the persistent cache off again (after `enable_compile_cache`)."""
    jax.config.update("jax_compilation_cache_dir", None)
    _reset()
