"""Multi-process (multi-host) JAX: start-up, global arrays from host data, host copies, barriers.

JAX's multi-controller model (the JAX guide "Multi-host and multi-process environments"): every
process runs the same program, `jax.devices()` lists the devices of all processes, a jitted step
over a mesh of those devices runs as one SPMD program with XLA's collectives (NCCL on GPU, gloo on
CPU) between processes, and each process can read and write only its own (addressable) shards.

Our loops draw the *global* batch deterministically from (seed, step) on every process, so
`global_array` builds the global array with `jax.make_array_from_callback`: each process cuts the
rows of its own devices out of the same host batch (the same call places replicated state). On one
process that is a plain `device_put`. A `HostBatch` stands for that host batch without holding it:
the callback asks it for the process's own rows only, so a process never gathers (or pages in from
a streamed dataset) the rows of another. `to_host` reads a pytree back to numpy: fully replicated arrays
from the process's own shard (no communication), arrays split across processes by
`multihost_utils.process_allgather` (a collective: call it on every process). Checkpoints and log
files are written by process 0 only (`is_main`); docs/multihost.md has the launch recipes.

`make_mesh`, `replicate` and `shard_batch` are the data-parallel placement every training loop uses
(a 1-D "data" mesh, state replicated, batches split along their batch axis).

`initialize()` calls `jax.distributed.initialize()` only when the environment asks for it (the
rules are in `distributed_args`), so one code path serves a laptop and a SLURM job. jax is imported
lazily: the CLI calls `initialize()` before any command runs and `--help` stays fast.
"""

from __future__ import annotations

import logging
import os
import re
import sys
from collections.abc import Mapping

log = logging.getLogger(__name__)

ENV_SWITCH = "JAXSCHUR_DISTRIBUTED"  # 1: initialise (JAX / SLURM auto-detection); 0: never
_TRUE, _FALSE = {"1", "true", "yes", "on"}, {"0", "false", "no", "off"}


def _slurm_tasks_on_node(env: Mapping[str, str]) -> int | None:
    """Tasks of this SLURM step on this node, from SLURM_STEP_TASKS_PER_NODE ("2(x3),1") and SLURM_NODEID."""
    spec = env.get("SLURM_STEP_TASKS_PER_NODE") or env.get("SLURM_TASKS_PER_NODE")
    if not spec:
        return None
    counts = []
    for part in spec.split(","):
        m = re.fullmatch(r"(\d+)(?:\(x(\d+)\))?", part.strip())
        if m is None:
            return None
        counts += [int(m.group(1))] * int(m.group(2) or 1)
    node = int(env.get("SLURM_NODEID", "0"))
    return counts[node] if node < len(counts) else None


def _slurm_local_device_ids(env: Mapping[str, str]) -> list[int] | None:
    """The GPUs this SLURM task should use, where JAX's default ([SLURM_LOCALID]) would be wrong:
    one task per node -> every GPU it sees; a task that sees exactly one GPU (SLURM bound it,
    --gpus-per-task=1) -> that one, local ordinal 0. None: leave JAX's default."""
    visible = [d for d in env.get("CUDA_VISIBLE_DEVICES", "").split(",") if d.strip()]
    per_node = _slurm_tasks_on_node(env)
    if visible and (per_node == 1 or len(visible) == 1):
        return list(range(len(visible)))
    if per_node == 1 and env.get("SLURM_GPUS_ON_NODE", "").isdigit():
        return list(range(int(env["SLURM_GPUS_ON_NODE"])))
    return None


def distributed_args(
    env: Mapping[str, str] | None = None,
    *,
    coordinator_address: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    local_device_ids: list[int] | None = None,
) -> dict | None:
    """Keyword arguments for `jax.distributed.initialize`, or None when this is a one-process run.

    Distributed when any explicit argument is given, or JAXSCHUR_DISTRIBUTED=1, or
    JAX_COORDINATOR_ADDRESS is set (with JAX_NUM_PROCESSES and JAX_PROCESS_ID, read here), or inside
    a SLURM step of more than one task (srun: SLURM_STEP_NUM_TASKS > 1; JAX reads SLURM_* itself). JAXSCHUR_DISTRIBUTED=0 turns
    the environment rules off (explicit arguments still count); a count of one process is a no-op.
    """
    env = os.environ if env is None else env
    explicit = any(v is not None for v in (coordinator_address, num_processes, process_id, local_device_ids))
    switch = env.get(ENV_SWITCH, "").strip().lower()
    if switch not in _TRUE | _FALSE | {""}:
        raise ValueError(f"{ENV_SWITCH}={env[ENV_SWITCH]!r}: use 1 (initialise jax.distributed) or 0 (never)")
    if not explicit and switch in _FALSE:
        return None
    coordinator_address = coordinator_address or env.get("JAX_COORDINATOR_ADDRESS") or None
    if num_processes is None and env.get("JAX_NUM_PROCESSES"):
        num_processes = int(env["JAX_NUM_PROCESSES"])
    if process_id is None and env.get("JAX_PROCESS_ID"):
        process_id = int(env["JAX_PROCESS_ID"])
    # srun sets SLURM_STEP_NUM_TASKS; a batch script's own shell (SLURM_NTASKS of the allocation, no
    # srun) is one process and must not wait for the others
    slurm_tasks = int(env.get("SLURM_STEP_NUM_TASKS") or 0)
    in_slurm_step = all(k in env for k in ("SLURM_JOB_ID", "SLURM_STEP_NODELIST", "SLURM_PROCID", "SLURM_LOCALID"))
    wanted = explicit or switch in _TRUE or coordinator_address is not None or (in_slurm_step and slurm_tasks > 1)
    if not wanted or num_processes == 1 or (num_processes is None and in_slurm_step and slurm_tasks == 1):
        return None
    if local_device_ids is None and not env.get("JAX_LOCAL_DEVICE_IDS") and in_slurm_step:
        local_device_ids = _slurm_local_device_ids(env)
    kw = {
        "coordinator_address": coordinator_address,
        "num_processes": num_processes,
        "process_id": process_id,
        "local_device_ids": local_device_ids,
    }
    return {k: v for k, v in kw.items() if v is not None}


def initialize(
    coordinator_address: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    local_device_ids: list[int] | None = None,
    **kwargs,
) -> bool:
    """Start jax.distributed when `distributed_args` says so (before any JAX computation). Idempotent;
    a no-op on one process. Extra kwargs (initialization_timeout, ...) go to jax.distributed.initialize.
    Returns whether this is a multi-process run."""
    if "jax" in sys.modules and sys.modules["jax"].distributed.is_initialized():
        return sys.modules["jax"].process_count() > 1
    args = distributed_args(
        coordinator_address=coordinator_address,
        num_processes=num_processes,
        process_id=process_id,
        local_device_ids=local_device_ids,
    )
    if args is None:
        return False  # without importing jax: the CLI's --help stays fast
    import jax

    if getattr(jax.config, "jax_cpu_collectives_implementation", "gloo") is None:  # CPU processes talk
        jax.config.update("jax_cpu_collectives_implementation", "gloo")  # through it (jax 0.9's default)
    jax.distributed.initialize(**args, **kwargs)
    log.info(
        "jax.distributed: process %d of %d, %d local / %d global devices",
        jax.process_index(),
        jax.process_count(),
        jax.local_device_count(),
        jax.device_count(),
    )
    return jax.process_count() > 1


def is_main() -> bool:
    """True on process 0, the one that writes checkpoints, logs and results (always true on one process)."""
    import jax

    return jax.process_index() == 0


class HostBatch:
    """A global host batch (B, ...) read by rows on demand: fetch(rows (n,) int64 in [0, B)) -> (n, ...)
    those rows (a pure function of the rows, the same on every process). `global_array` fetches only
    the rows of this process's devices; indexing and `np.asarray` fetch what they select."""

    def __init__(self, shape, dtype, fetch):
        import numpy as np

        self.shape, self.dtype, self.fetch = tuple(int(n) for n in shape), np.dtype(dtype), fetch

    @property
    def ndim(self) -> int:
        return len(self.shape)

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, index):
        import numpy as np

        index = index if isinstance(index, tuple) else (index,)
        rows = np.arange(self.shape[0])[index[0]]
        out = np.asarray(self.fetch(np.atleast_1d(rows)), self.dtype)
        assert out.shape == (np.atleast_1d(rows).size,) + self.shape[1:], (out.shape, self.shape)
        return out[(0,) + index[1:]] if rows.ndim == 0 else out[(slice(None),) + index[1:]]

    def __array__(self, dtype=None, copy=None):
        out = self[:]
        return out if dtype is None else out.astype(dtype)


def global_array(x, sharding):
    """The global jax.Array with `sharding` whose value is the host array `x` (the same on every
    process): each process supplies only its addressable shards. A jax array is moved by device_put,
    unless it is process-local and `sharding` spans other processes: then it goes through the host.
    A `HostBatch` is asked for the rows of this process's devices alone."""
    import jax
    import numpy as np

    if isinstance(x, HostBatch):
        return jax.make_array_from_callback(x.shape, sharding, x.__getitem__)
    if isinstance(x, jax.Array):
        if sharding.is_fully_addressable or not x.is_fully_addressable:
            return jax.device_put(x, sharding)
        x = jax.device_get(x)
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])


def to_host(tree):
    """Numpy arrays of a pytree of (possibly global) arrays. Fully replicated arrays are read from this
    process's own shard; arrays split across processes are all-gathered, a collective that every
    process must enter in the same order (so call this on every process, then write on process 0)."""
    import jax
    import numpy as np
    from jax.experimental import multihost_utils

    leaves, treedef = jax.tree_util.tree_flatten(tree)
    split = [
        i
        for i, x in enumerate(leaves)
        if isinstance(x, jax.Array) and not x.is_fully_addressable and not x.is_fully_replicated
    ]
    gathered = {}
    if split:
        gathered = dict(zip(split, multihost_utils.process_allgather([leaves[i] for i in split], tiled=True)))
    out = []
    for i, x in enumerate(leaves):
        if i in gathered:
            x = gathered[i]
        elif isinstance(x, jax.Array) and not x.is_fully_addressable:
            x = x.addressable_shards[0].data
        out.append(np.asarray(jax.device_get(x)))
    return jax.tree_util.tree_unflatten(treedef, out)


def barrier(name: str) -> None:
    """Wait until every process gets here (no-op on one process); e.g. after process 0 saved a
    checkpoint that the others read next."""
    import jax

    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


# ----------------------------------------------------------------------------- the data mesh


def make_mesh(devices=None):
    """1-D mesh with axis "data" over `devices` (default: jax.devices(), every process's devices;
    the local ones on a one-process run)."""
    import jax
    import numpy as np
    from jax.sharding import Mesh

    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), ("data",))


def replicate(tree, mesh):
    """Place every leaf, replicated, on the mesh (every process must pass the same values: the same
    seed, or the same checkpoint). Leaves go through distinct host copies first: the state is donated
    to the step, and a tree with two leaves sharing one buffer (vq.init_vq_state's embed_sum is its
    codebook) would be donated twice (an error on 1 device, a crash on several)."""
    import jax
    import numpy as np
    from jax.sharding import NamedSharding
    from jax.sharding import PartitionSpec as P

    host = jax.tree_util.tree_map(lambda a: np.array(a, copy=True), to_host(tree))
    sharding = NamedSharding(mesh, P())
    return jax.tree_util.tree_map(lambda a: global_array(a, sharding), host)


def shard_batch(x, mesh):
    """The global batch `x` (B, ...) (the same on every process; an array or a `HostBatch`) split
    along B over the mesh; each process places (a HostBatch: reads) only its own devices' rows."""
    from jax.sharding import NamedSharding
    from jax.sharding import PartitionSpec as P

    n = mesh.devices.size
    assert x.shape[0] % n == 0, f"batch size {x.shape[0]} must be divisible by the number of devices in the mesh ({n})"
    return global_array(x, NamedSharding(mesh, P("data")))
