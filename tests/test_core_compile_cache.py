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
