"""Test configuration: CPU only, two host devices, loud rank promotion (Equinox's conftest habit)."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
from jaxschur.core.xla_env import cpu_flags  # noqa: E402  (standard library only)

# two host devices, and CPU collectives that wait for a late device instead of ending the process
# (core/xla_env.py: two test workers and multi-process tests share the cores)
os.environ["XLA_FLAGS"] = cpu_flags(os.environ.get("XLA_FLAGS", ""), devices=2)
from jaxschur.gl import configure_mujoco_gl  # noqa: E402

configure_mujoco_gl()  # before the first `import mujoco`

import gc  # noqa: E402

import jax  # noqa: E402
import pytest  # noqa: E402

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


@pytest.fixture(scope="module", autouse=True)
def _drop_compiled_programs():
    """After each test module, drop every compiled program. XLA's CPU JIT maps memory regions for
    each executable it keeps (~18 per small jitted function here), and past the kernel's
    vm.max_map_count (65530) the next compile fails ("LLVM compilation error: Cannot allocate
    memory") and segfaults: what ended a test worker that had kept every module's programs, twice,
    in the same late test. Cleared, they are unmapped; a later module that needs one compiles it
    again (the MJX modules share theirs through the persistent cache on disk), so they are dropped
    only once a worker holds over MAX_MAPS (one module has added up to ~30,000)."""
    yield
    try:
        with open("/proc/self/maps") as f:
            held = sum(1 for _ in f)
    except OSError:  # no /proc: drop them every time
        held = MAX_MAPS + 1
    if held > MAX_MAPS:
        jax.clear_caches()
        gc.collect()


MAX_MAPS = 20_000
