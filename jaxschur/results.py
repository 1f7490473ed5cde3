"""Results files under `results/` (see shared RESULTS.md): one JSON object with a `runs` list.

A run carries device, date, git commit, versions and the exact command; recording a run replaces the
earlier run of the same device + preset and leaves other devices' runs alone. Writes are atomic.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path

from jaxschur.core.io import atomic_write_bytes

RESULTS_DIR = Path(__file__).resolve().parents[1] / "results"
_PACKAGES = ("jax", "jaxlib", "numpy", "mujoco", "mujoco-mjx", "brax", "opencv-python-headless")


def device_name() -> str:
    """'cpu-<n>core' on CPU, else the accelerator's name (e.g. 'NVIDIA H100 80GB HBM3')."""
    import os

    import jax

    dev = jax.devices()[0]
    if dev.platform == "cpu":
        return f"cpu-{os.cpu_count()}core"
    return getattr(dev, "device_kind", dev.platform)


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in _PACKAGES:
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            pass
    return out


def git_commit() -> str:
    """The checkout's short commit; JAXSCHUR_GIT_COMMIT overrides it (a copy of the tree sent to
    another machine carries no, or a stale, .git: say there what was sent)."""
    if os.environ.get("JAXSCHUR_GIT_COMMIT"):
        return os.environ["JAXSCHUR_GIT_COMMIT"]
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=RESULTS_DIR.parent, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def invocation() -> str:
    """The command line that started this process, as `python -m module args` where it was one."""
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    prog = f"python -m {spec.name}" if spec is not None and spec.name else f"python {sys.argv[0]}"
    return " ".join([prog, *sys.argv[1:]])


def run_header(preset: str, command: str | None = None, device: str | None = None) -> dict:
    """device: default `device_name()`; pass it from a process that measured on it when this one
    must not initialise jax (a parent that leaves the accelerator to its subprocesses)."""
    return {
        "device": device or device_name(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "git_commit": git_commit(),
        "versions": versions(),
        "command": command or invocation(),
        "preset": preset,
    }


def record_run(
    name: str, run: dict, results_dir: Path | None = None, supersedes=None, replace_same: bool = True
) -> Path:
    """Append `run` to `results/<name>`, replacing a run with the same device and preset (unless
    replace_same is false), and any run for which `supersedes(old_run)` is true (e.g. one whose
    results the new run carries)."""

    path = Path(results_dir or RESULTS_DIR) / name
    doc = json.loads(path.read_text()) if path.is_file() else {"runs": []}
    doc["runs"] = [
        r
        for r in doc["runs"]
        if not (replace_same and (r.get("device"), r.get("preset")) == (run["device"], run["preset"]))
        and not (supersedes and supersedes(r))
    ]
    doc["runs"].append(run)
    atomic_write_bytes(path, (json.dumps(doc, indent=2) + "\n").encode())
    return path
