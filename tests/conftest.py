"""Test configuration: CPU only, two host devices, loud rank promotion (Equinox's conftest habit)."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
from jaxschur.core.xla_env import cpu_flags  # noqa: E402  (standard library only)

# two host devices, and CPU collectives that wait for a late device instead of ending the process
# (core/xla_env.py: two test workers and multi-process tests share the cores)
os.environ["XLA_FLAGS"] = cpu_flags(os.environ.get("XLA_FLAGS", ""), devices=2)
from jaxschur.gl import configure_mujoco_gl  # noqa: E402

configure_mujoco_gl()  # before the first `import mujoco`

import jax  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_enable_x64", False)

# The heaviest modules first (MJX programs, real PPO, multi-process runs, big compiles), so that with
# `pytest -n 2 --dist loadfile --no-loadscope-reorder` (the Makefile's `make test`; without the last
# flag xdist sends the files with the most tests first) the two workers start on them and the light
# modules fill in behind: the suite's wall time is then about its CPU time / 2, not the heaviest
# module's tail. A module missing here keeps its place after these.
HEAVY_FIRST = (  # by their share of the suite's time in a 2-worker run
    "test_tracker_multihost",  # its one test runs ~17 min on 2 busy cores: started first, it is no tail
    "test_curate",
    "test_tracker_train",
    "test_retarget",
    "test_generate_cli",
    "test_generate_model",
    "test_decode_fusion",
    "test_envs_g1",
    "test_evaluator",
    "test_tokenizer_train",
    "test_tokenizer_human",
    "test_mdm",
    "test_multihost",
)


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    items.sort(key=lambda item: rank.get(item.module.__name__.rpartition(".")[2], len(rank)))
