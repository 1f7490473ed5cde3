"""The persistent compilation cache: on inside the block, small programs kept, the setting restored."""

import jax
import jax.numpy as jnp
import numpy as np

from jaxschur.core.compile_cache import compile_cache


def test_block_caches_small_programs_and_restores_the_setting(tmp_path):
    before = (jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs)
    with compile_cache(str(tmp_path)):
        assert jax.config.jax_compilation_cache_dir == str(tmp_path)
        out = jax.jit(lambda x: jnp.sin(x) * 3.0 + 1.25)(jnp.arange(5.0))
        assert any(tmp_path.iterdir())  # a program that compiles in milliseconds is written too
        with compile_cache(str(tmp_path / "other")):  # one already set stands
            assert jax.config.jax_compilation_cache_dir == str(tmp_path)
    np.testing.assert_allclose(out, np.sin(np.arange(5.0)) * 3.0 + 1.25, rtol=1e-6)
    assert (jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs) == before


def test_persistent_keeps_the_traced_program_for_a_later_process(tmp_path, caplog):
    """`persistent`: with the cache on, the exported program is written once and a later process
    (here: the in-memory table cleared) runs it without tracing the function again; same values;
    static arguments and shapes key it; a torn file is traced again; with the cache off it is the jit."""
    import dataclasses
    import functools

    from jaxschur.core import compile_cache as CC

    @dataclasses.dataclass(frozen=True)
    class Cfg:
        scale: float

    traces = []

    @functools.partial(CC.persistent, name="test.scaled")
    @functools.partial(jax.jit, static_argnums=0)
    def scaled(cfg, x, tree):
        traces.append(x.shape)
        return jnp.sin(x) * cfg.scale + tree["b"]

    x, tree = np.arange(6.0, dtype=np.float32), {"b": np.float32(0.5)}
    want = np.sin(x) * 2.0 + 0.5
    with compile_cache(str(tmp_path)):
        np.testing.assert_allclose(scaled(Cfg(2.0), x, tree), want, rtol=1e-6)
        files = list((tmp_path / "exported").iterdir())
        assert len(files) == 1 and len(traces) == 1
        CC._LOADED.clear()
        np.testing.assert_allclose(scaled(Cfg(2.0), x, tree), want, rtol=1e-6)
        assert len(traces) == 1  # loaded, not traced
        scaled(Cfg(3.0), x, tree), scaled(Cfg(2.0), x[:4], tree)  # another config, another shape
        assert len(traces) == 3 and len(list((tmp_path / "exported").iterdir())) == 3
        files[0].write_bytes(b"torn")
        CC._LOADED.clear()
        np.testing.assert_allclose(scaled(Cfg(2.0), x, tree), want, rtol=1e-6)
        assert "unreadable exported program" in caplog.text and files[0].stat().st_size > 100  # written anew
    traces.clear()
    np.testing.assert_allclose(scaled(Cfg(2.0), x, tree), want, rtol=1e-6)  # cache off: the jit itself
    assert not (tmp_path / "other").exists()
