"""XLA settings that live in the environment (XLA_FLAGS) and so must be set before JAX starts its
backend. Standard library only: import it before `jax` initialises anything.

CPU collectives across host devices (`--xla_force_host_platform_device_count`, `jax_num_cpu_devices`)
meet in a rendezvous, and by default XLA ends the process when a device's thread is 60 s late (a
warning at 20 s, then "Termination timeout ... of 40 seconds exceeded. Exiting to ensure a consistent
program state"). On a machine whose cores are shared (two test workers, a multi-process run, other
jobs) a thread can be that late without anything being wrong; `PATIENT_COLLECTIVES` makes XLA wait
(it still warns when stuck).
"""

from __future__ import annotations

import os

PATIENT_COLLECTIVES = (
    "--xla_cpu_collective_call_terminate_timeout_seconds=3600",
    "--xla_cpu_collective_timeout_seconds=3600",
)


def with_flags(flags: str, *more: str) -> str:
    """XLA_FLAGS `flags` with each of `more` appended unless that flag (its name) is already set."""
    out = flags.split()
    for flag in more:
        name = flag.split("=", 1)[0]
        if not any(f.split("=", 1)[0] == name for f in out):
            out.append(flag)
    return " ".join(out)


def cpu_flags(flags: str = "", devices: int | None = None) -> str:
    """`flags` plus the patient CPU collectives (unless set there), and exactly `devices` host
    devices if given (in place of a count `flags` names)."""
    if devices:
        name = "--xla_force_host_platform_device_count"
        flags = " ".join([*(f for f in flags.split() if f.split("=", 1)[0] != name), f"{name}={devices}"])
    return with_flags(flags, *PATIENT_COLLECTIVES)


def use_patient_cpu_collectives() -> None:
    """Put PATIENT_COLLECTIVES into this process's XLA_FLAGS (effective if JAX has not started its
    backend yet; the flags a user set stay as they are)."""
    os.environ["XLA_FLAGS"] = cpu_flags(os.environ.get("XLA_FLAGS", ""))
