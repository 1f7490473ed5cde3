"""Atomic file writes: readers see the old file or the whole new one, never a torn one.

Everything the pipeline writes (motions, clips, shards, manifests, checkpoints, results, videos)
goes through `atomic_write`: the content is written to a temp file in the target's folder, fsynced,
and `os.replace`d onto the target, then the folder is fsynced so the rename survives a crash.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Callable


def _fsync_dir(directory: str) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _file_mode() -> int:
    """0o666 less the umask: what `open()` would have created (mkstemp makes 0o600 files)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def atomic_write(path, write: Callable[[str], None], *, suffix: str = ".tmp") -> Path:
    """Call `write(tmp_path)` on a temp file beside `path`, then move it onto `path`.

    `suffix` lets writers that pick a format from the extension (opencv's VideoWriter) see the right one.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, _file_mode())  # shared datasets and results must stay readable by others
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    _fsync_dir(str(path.parent))
    return path


def atomic_write_bytes(path, data: bytes) -> Path:
    return atomic_write(path, lambda tmp: Path(tmp).write_bytes(data))


def atomic_write_text(path, text: str) -> Path:
    return atomic_write(path, lambda tmp: Path(tmp).write_text(text))


def read_npz(path, what: str, fix: str) -> dict:
    """Every array of an .npz (no pickles), or a ValueError naming the file, what it should have been
    and `fix` (how to make it again); a missing file stays FileNotFoundError."""
    import numpy as np

    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise
    except Exception as e:  # zipfile.BadZipFile, EOFError, npy format errors, pickled objects
        raise ValueError(
            f"{path}: not a readable {what} ({type(e).__name__}: {' '.join(str(e).split())}); {fix}"
        ) from e


class MemmapCache(dict):
    """Read-only `.npy` memory maps by key, at most `limit` open (each holds a file descriptor), the
    least recently used dropped first. `load(key, path)` maps the file on the first use of `key`."""

    def __init__(self, limit: int = 256):
        super().__init__()
        self.limit = limit

    def load(self, key, path):
        import numpy as np

        arr = self.pop(key, None)  # re-inserted below: dicts keep insertion order, so this is the LRU
        if arr is None:
            arr = np.load(path, mmap_mode="r")
        self[key] = arr
        while len(self) > self.limit:
            del self[next(iter(self))]
        return arr
