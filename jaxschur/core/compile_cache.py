"""JAX's persistent compilation cache: a later process loads a program compiled before instead of
compiling it again (the tracker's later chunks, `generate` after its first call).

The folder is $JAXSCHUR_JAX_CACHE, else ~/.cache/jaxschur/jax. JAX keys each entry by the program,
the JAX version and the device, so a changed program or another machine simply misses.

JAX's cache holds compiled programs, but a process still traces and lowers every function before it
can look one up, and for the IK that tracing is most of a short call's time (12 s of `solve_first`
on a CPU). `persistent` keeps the traced program too: while the cache is on, a wrapped function's
exported (jax.export) program for its static arguments and argument shapes lives in the cache
folder's exported/, keyed also by the package's source, so a later process loads it instead of
tracing, and any change of the code misses.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import logging
import os
from pathlib import Path

import jax
import numpy as np

log = logging.getLogger(__name__)

DEFAULT_DIR = "~/.cache/jaxschur/jax"


def rows_bucket(n: int, cap: int) -> int:
    """Rows a batch of n is padded to before a jitted call: the next power of two, at most cap, so
    calls of any size compile a few programs (pad by repeating a row, then cut the output)."""
    return min(1 << max(n - 1, 0).bit_length(), cap)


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


# ------------------------------------------------------------------------- traced programs, kept


@functools.lru_cache(maxsize=1)
def source_key() -> str:
    """sha256 of the package's Python sources (any code change gives new exported programs)."""
    h = hashlib.sha256()
    root = Path(__file__).resolve().parents[1]
    for p in sorted(root.rglob("*.py")):
        h.update(str(p.relative_to(root)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()


_LOADED: dict[str, object] = {}  # key -> jitted call of its exported program (one per process)


def _single_device(leaves) -> bool:
    return all(not isinstance(x, jax.Array) or len(x.sharding.device_set) == 1 for x in leaves)


def persistent(fn=None, *, static_argnums: tuple[int, ...] = (0,), name: str | None = None):
    """Wrap a jitted `fn` whose `static_argnums` and keyword arguments are its static ones, hashable
    configs whose repr names them (`@persistent`, or `@persistent(static_argnums=())` for keywords only;
    `name`: the key's name of the function, default its module and qualified name): while
    the persistent cache is on (`compile_cache`), a call uses the exported program of these static
    arguments and argument shapes from the cache folder (exported and written there on a miss), so a
    later process skips tracing; with the cache off, or arguments spread over several devices, it
    calls `fn` itself. Same results: the program is the one `fn` traces (no donation)."""
    if fn is None:
        return functools.partial(persistent, static_argnums=static_argnums, name=name)
    from jax import export

    from jaxschur.core.io import atomic_write_bytes

    @functools.wraps(fn)
    def call(*args, **kw):
        folder = jax.config.jax_compilation_cache_dir
        static = (tuple(args[i] for i in static_argnums), sorted(kw.items()))
        dyn = tuple(a for i, a in enumerate(args) if i not in static_argnums)
        leaves, tree = jax.tree.flatten(dyn)
        if not folder or not _single_device(leaves):
            return fn(*args, **kw)
        shapes = [(np.shape(x), str(jax.numpy.result_type(x))) for x in leaves]
        ident = (
            name or f"{fn.__module__}.{fn.__qualname__}",
            static,
            str(tree),
            shapes,
            jax.__version__,
            jax.default_backend(),
        )
        key = hashlib.sha256(repr((ident, source_key())).encode()).hexdigest()
        run = _LOADED.get(key)
        if run is None:
            path = Path(os.path.expanduser(folder)) / "exported" / f"{key}.bin"
            exp = None
            if path.is_file():
                try:
                    exp = export.deserialize(bytearray(path.read_bytes()))
                except Exception as e:  # a torn or foreign file: export again
                    log.warning("%s: unreadable exported program (%s); tracing again", path, e)
            if exp is None:

                def traced(*d):
                    it = iter(d)
                    return fn(*(args[i] if i in static_argnums else next(it) for i in range(len(args))), **kw)

                specs = [jax.ShapeDtypeStruct(s, d) for s, d in shapes]
                exp = export.export(jax.jit(traced))(*jax.tree.unflatten(tree, specs))
                path.parent.mkdir(parents=True, exist_ok=True)
                atomic_write_bytes(path, exp.serialize())
            run = _LOADED[key] = jax.jit(exp.call)
        return run(*dyn)

    return call
