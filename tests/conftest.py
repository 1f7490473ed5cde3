"""Test configuration: CPU only, two host devices, loud rank promotion (Equinox's conftest habit)."""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()
from jaxschur.gl import configure_mujoco_gl  # noqa: E402

configure_mujoco_gl()  # before the first `import mujoco`

import jax  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_enable_x64", False)
