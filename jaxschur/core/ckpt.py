"""Checkpoints anyone can read: pytrees as `/`-keyed safetensors plus a config.json beside them.

Layout of one checkpoint directory (big_vision's flat npz keys, nanoGPT's `model_args` next to the
weights):
  params.safetensors     the parameter pytree, keys like "enc/conv0/w" (list/tuple items by index)
  opt_state.safetensors  optional optimiser state, same keying
  config.json            {"format", "step", "config", "rng", "rng_impl", "extra", "files"}; written
                         last, so a directory without it is an incomplete checkpoint
Every file is written to a temp file in the same directory, fsynced and `os.replace`d into place,
so a crash never leaves a half-written file under the final name. Loading needs no skeleton built
from code; given a template (`like`) it refuses files whose keys, shapes or dtypes differ and names
each offending key. safetensors' numpy API has no bfloat16, so dtypes it lacks (bfloat16, float8...)
are stored as same-width unsigned ints and their true dtype recorded in the file's metadata under
"jaxschur.dtypes"; this module restores them.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
from typing import Any

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
from safetensors import safe_open
from safetensors.numpy import load_file, save_file

from jaxschur.core.config import to_dict
from jaxschur.core.io import atomic_write

FORMAT = "jaxschur-ckpt-1"
PARAMS_FILE, OPT_FILE, META_FILE = "params.safetensors", "opt_state.safetensors", "config.json"
_DTYPES_KEY = "jaxschur.dtypes"
_NATIVE = {
    np.dtype(t)
    for t in (
        np.float64,
        np.float32,
        np.float16,
        np.int64,
        np.int32,
        np.int16,
        np.int8,
        np.uint64,
        np.uint32,
        np.uint16,
        np.uint8,
        np.bool_,
        np.complex64,
    )
}
_STEP_DIR = re.compile(r"^step_(\d+)$")


class CheckpointMismatchError(ValueError):
    """A checkpoint file's keys, shapes or dtypes differ from the template it is loaded into."""


# --------------------------------------------------------------------------------- flat pytrees


def _path_key(path) -> str:
    parts = []
    for entry in path:
        if isinstance(entry, jax.tree_util.DictKey):
            part = str(entry.key)
        elif isinstance(entry, jax.tree_util.SequenceKey):
            part = str(entry.idx)
        elif isinstance(entry, jax.tree_util.GetAttrKey):
            part = entry.name
        elif isinstance(entry, jax.tree_util.FlattenedIndexKey):
            part = str(entry.key)
        else:
            raise TypeError(f"unsupported pytree node on path {path}: {entry!r}")
        if not part or "/" in part:
            raise ValueError(f"pytree key {part!r} must be non-empty and contain no '/' (path {path})")
        parts.append(part)
    if not parts:
        raise ValueError("cannot flatten a bare leaf: the pytree root must be a dict, list or tuple")
    return "/".join(parts)


def _keyed_leaves(tree):
    """([key], [leaf], treedef) in treedef order."""
    with_path, treedef = jax.tree_util.tree_flatten_with_path(tree)
    return [_path_key(p) for p, _ in with_path], [x for _, x in with_path], treedef


def flatten_pytree(tree) -> dict[str, np.ndarray]:
    """Nested dicts/lists/tuples of arrays -> {"a/b/0/w": np.ndarray}. None leaves are dropped."""
    keys, leaves, _ = _keyed_leaves(tree)
    out = {}
    for k, x in zip(keys, leaves):
        if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            raise TypeError(f"{k!r} is a typed PRNG key; pass keys through save_checkpoint(rng=...)")
        out[k] = np.asarray(x)
    return out


def unflatten_pytree(flat: dict[str, Any]) -> dict:
    """{"a/b": x} -> {"a": {"b": x}}. Integer-looking keys stay string dict keys; to get lists or
    tuples back, load with a template (`load_checkpoint(..., like=...)`)."""
    root: dict = {}
    for key in sorted(flat):  # a prefix sorts before its extensions, so leaf/prefix clashes surface below
        *parents, last = key.split("/")
        node = root
        for i, part in enumerate(parents):
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ValueError(f"key {key!r} nests under leaf {'/'.join(parents[: i + 1])!r}")
        node[last] = flat[key]
    return root


# ------------------------------------------------------------------------------ file primitives


def _save_arrays(path: str, tree) -> None:
    flat, dtypes = {}, {}
    for k, x in flatten_pytree(tree).items():
        if x.dtype not in _NATIVE:
            dtypes[k] = x.dtype.name
            x = x.view(np.dtype(f"u{x.dtype.itemsize}"))
        flat[k] = x if x.flags.c_contiguous else x.copy(order="C")  # ascontiguousarray would make 0-d 1-d
    metadata = {_DTYPES_KEY: json.dumps(dtypes)} if dtypes else None
    atomic_write(path, lambda tmp: save_file(flat, tmp, metadata=metadata))


def _load_arrays(path: str) -> dict[str, np.ndarray]:
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such file (an incomplete checkpoint?)")
    try:
        with safe_open(path, framework="np") as f:
            metadata = f.metadata() or {}
        flat = load_file(path)
        for k, name in json.loads(metadata.get(_DTYPES_KEY, "{}")).items():
            flat[k] = flat[k].view(np.dtype(getattr(ml_dtypes, name)))
    except Exception as e:  # SafetensorError (truncated / corrupt header), bad dtype metadata
        raise ValueError(
            f"{path}: not a readable safetensors file ({type(e).__name__}: {' '.join(str(e).split())}); "
            "the checkpoint is damaged, save or copy it again"
        ) from e
    return flat


def _json_default(x):
    if isinstance(x, (np.ndarray, np.generic, jax.Array)):
        return np.asarray(x).tolist()
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return to_dict(x)
    raise TypeError(f"cannot write {type(x).__name__} to config.json")


def _fmt_shape(shape) -> str:
    return "(" + ",".join(map(str, shape)) + ("," if len(shape) == 1 else "") + ")"


def _restore(flat: dict[str, np.ndarray], like, what: str):
    """Check flat against template `like` and rebuild like's structure, or raise a named mismatch."""
    keys, leaves, treedef = _keyed_leaves(like)
    expected = dict(zip(keys, leaves))
    problems = []
    missing = [k for k in keys if k not in flat]
    unexpected = sorted(k for k in flat if k not in expected)
    if missing:
        problems.append("missing keys (expected, not in file): " + ", ".join(map(repr, missing)))
    if unexpected:
        problems.append("unexpected keys (in file, not expected): " + ", ".join(map(repr, unexpected)))
    for k in keys:
        if k not in flat:
            continue
        want = expected[k]
        shape, dtype = (want.shape, want.dtype) if hasattr(want, "dtype") else (np.shape(want), np.asarray(want).dtype)
        if tuple(flat[k].shape) != tuple(shape):
            problems.append(
                f"shape mismatch at {k!r}: file {_fmt_shape(flat[k].shape)} vs expected {_fmt_shape(shape)}"
            )
        elif flat[k].dtype != np.dtype(dtype):
            problems.append(f"dtype mismatch at {k!r}: file {flat[k].dtype} vs expected {np.dtype(dtype)}")
    if problems:
        raise CheckpointMismatchError(f"{what} does not match the template:\n  " + "\n  ".join(problems))
    return jax.tree_util.tree_unflatten(treedef, [flat[k] for k in keys])


# ------------------------------------------------------------------------------- public save/load


def step_dir(root: str, step: int) -> str:
    """root/step_XXXXXXXX, the directory name `latest_checkpoint` looks for."""
    return os.path.join(root, f"step_{int(step):08d}")


def save_checkpoint(
    ckpt_dir: str, params, *, config, step: int, rng=None, opt_state=None, extra_state: dict | None = None
) -> str:
    """Write params (and opt_state) as safetensors, then config.json last. Returns ckpt_dir.

    config: a dataclass (stored via `to_dict`) or a JSON-ready dict. rng: a typed key
    (`jax.random.key`) or raw uint32 key data (`jax.random.PRNGKey`), any batch shape.
    extra_state: JSON-ready metadata such as the data position, returned as meta["extra"].
    Re-saving into an existing directory first removes its config.json, so until the new one
    lands the directory reads as incomplete rather than as a mix of old and new files.
    Multi-process runs: only process 0 writes (the others return at once); pass host (numpy) copies,
    e.g. `jaxschur.core.parallel.to_host`, which every process calls.
    """
    if jax.process_index() != 0:  # one writer on a shared filesystem (docs/multihost.md)
        return ckpt_dir
    os.makedirs(ckpt_dir, exist_ok=True)
    meta_path = os.path.join(ckpt_dir, META_FILE)
    if os.path.exists(meta_path):
        os.remove(meta_path)
    _save_arrays(os.path.join(ckpt_dir, PARAMS_FILE), params)
    files = [PARAMS_FILE]
    opt_path = os.path.join(ckpt_dir, OPT_FILE)
    if opt_state is not None:
        _save_arrays(opt_path, opt_state)
        files.append(OPT_FILE)
    elif os.path.exists(opt_path):
        os.remove(opt_path)
    rng_data, rng_impl = None, None
    if rng is not None:
        if jnp.issubdtype(rng.dtype, jax.dtypes.prng_key):
            rng_impl, rng = jax.random.key_impl(rng), jax.random.key_data(rng)
            if not isinstance(rng_impl, str):
                raise TypeError(f"rng uses an unregistered PRNG implementation {rng_impl!r}")
        rng = np.asarray(rng)
        if rng.dtype != np.uint32:
            raise TypeError(f"rng must be a typed PRNG key or uint32 key data, got dtype {rng.dtype}")
        rng_data = rng.tolist()
    meta = {
        "format": FORMAT,
        "step": int(step),
        "config": to_dict(config) if dataclasses.is_dataclass(config) else (config or {}),
        "rng": rng_data,
        "rng_impl": rng_impl,
        "extra": extra_state or {},
        "files": files,
    }
    text = json.dumps(meta, indent=2, default=_json_default)

    def write(tmp):
        with open(tmp, "w") as f:
            f.write(text)

    atomic_write(meta_path, write)
    return ckpt_dir


def load_meta(ckpt_dir: str) -> dict:
    """A checkpoint's config.json as saved ({"step", "config", "extra", "files", ...}), without reading
    its arrays; a missing, damaged or foreign file is refused with what to do."""
    meta_path = os.path.join(ckpt_dir, META_FILE)
    if not os.path.exists(meta_path):
        raise FileNotFoundError(f"{ckpt_dir} has no {META_FILE}: not a checkpoint, or an incomplete one")
    try:
        with open(meta_path, encoding="utf-8") as f:
            meta = json.load(f)
    except ValueError as e:  # JSONDecodeError, UnicodeDecodeError
        raise ValueError(
            f"{meta_path}: not valid JSON ({type(e).__name__}: {e}); the checkpoint is damaged, save or copy it again"
        ) from e
    if not isinstance(meta, dict) or not isinstance(meta.get("step"), int):
        raise ValueError(f"{meta_path}: not a checkpoint's config.json (no integer 'step'); save or copy it again")
    return meta


def load_checkpoint(ckpt_dir: str, like=None, *, opt_like=None):
    """Read a checkpoint. Returns (params, meta); arrays are numpy.

    like / opt_like: template pytrees (arrays or jax.ShapeDtypeStruct leaves); when given, the file
    must have exactly the template's keys, shapes and dtypes (else CheckpointMismatchError) and the
    result takes the template's structure (lists, tuples). Without one, nested dicts.
    meta: {"step", "config" (dict; rebuild with config.from_dict), "rng" (restored key or None),
    "extra", "opt_state" (pytree or None), "path"}.
    """
    meta = load_meta(ckpt_dir)

    def read(name, template):
        flat = _load_arrays(os.path.join(ckpt_dir, name))
        return unflatten_pytree(flat) if template is None else _restore(flat, template, f"{ckpt_dir}/{name}")

    params = read(PARAMS_FILE, like)
    opt_state = read(OPT_FILE, opt_like) if OPT_FILE in meta.get("files", []) else None
    rng = meta.get("rng")
    if rng is not None:
        rng = jnp.asarray(np.asarray(rng, np.uint32))
        if meta.get("rng_impl"):
            rng = jax.random.wrap_key_data(rng, impl=meta["rng_impl"])
    return params, {
        "step": meta["step"],
        "config": meta.get("config", {}),
        "rng": rng,
        "extra": meta.get("extra", {}),
        "opt_state": opt_state,
        "path": ckpt_dir,
    }


def _step_dirs(root: str) -> list[tuple[int, str]]:
    """(step, name) of root's step_N directories, complete or not, in numeric order (names are padded to
    8 digits, so past 99,999,999 steps their string order is not their step order)."""
    if not os.path.isdir(root):
        return []
    return sorted((int(m.group(1)), m.group(0)) for m in map(_STEP_DIR.match, os.listdir(root)) if m)


def checkpoint_steps(root: str) -> list[int]:
    """The steps of root's step_N directories, complete or not, in numeric order."""
    return [step for step, _ in _step_dirs(root)]


def prune_checkpoints(root: str, keep: int) -> list[str]:
    """Delete all but the `keep` highest-step step_N directories of root; returns the deleted paths."""
    dirs = _step_dirs(root)
    gone = [os.path.join(root, name) for _, name in dirs[: max(0, len(dirs) - keep)]]
    for path in gone:
        shutil.rmtree(path, ignore_errors=True)
    return gone


def latest_checkpoint(root: str) -> str | None:
    """Path of the highest root/step_XXXXXXXX holding a config.json (a complete checkpoint), or None."""
    if not os.path.isdir(root):
        return None
    best = None
    for name in os.listdir(root):
        m = _STEP_DIR.match(name)
        if m and os.path.isfile(os.path.join(root, name, META_FILE)):
            if best is None or int(m.group(1)) > best[0]:
                best = (int(m.group(1)), name)
    return None if best is None else os.path.join(root, best[1])
