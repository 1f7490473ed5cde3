"""core/xla_env.py: the XLA_FLAGS it writes, and that this jaxlib accepts them (an unknown flag in
XLA_FLAGS ends the process at backend start-up)."""

import subprocess
import sys

from jaxschur.core.xla_env import PATIENT_COLLECTIVES, cpu_flags, with_flags


def test_flags_are_added_once_and_a_users_setting_is_kept():
    assert with_flags("--a=1 --b=2", "--b=3", "--c=4") == "--a=1 --b=2 --c=4"
    flags = cpu_flags("--xla_cpu_collective_timeout_seconds=5 --xla_force_host_platform_device_count=8", devices=2)
    parts = flags.split()
    assert "--xla_cpu_collective_timeout_seconds=5" in parts  # the user's value stays
    assert [p for p in parts if p.startswith("--xla_force_host_platform_device_count")] == [
        "--xla_force_host_platform_device_count=2"
    ]  # devices replaces the count
    assert all(f in cpu_flags() for f in PATIENT_COLLECTIVES) and cpu_flags(cpu_flags()) == cpu_flags()


def test_this_jaxlib_runs_a_cpu_collective_under_the_flags():
    code = (
        "import jax, jax.numpy as jnp, numpy as np\n"
        "from jax.sharding import Mesh, PartitionSpec as P\n"
        "m = Mesh(np.array(jax.devices()), ('d',))\n"
        "f = jax.jit(jax.shard_map(lambda x: jax.lax.psum(x, 'd'), mesh=m, in_specs=P('d'), out_specs=P()))\n"
        "print(len(jax.devices()), float(f(jnp.arange(2.0))[0]))\n"
    )
    env = {"JAX_PLATFORMS": "cpu", "XLA_FLAGS": cpu_flags(devices=2), "PATH": "/usr/bin:/bin"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["2", "1.0"]
