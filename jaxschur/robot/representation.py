"""The per-frame motion representation of SCHUR (paper Sec. IV-B) and its naive ablation.

    e = concat(root_pos 3, root_rpy 3, dof 29, kpos 17x3, krpy 17x3)  -> E = 137
    naive = concat(root_pos 3, root_rpy 3, dof 29)                     -> E = 35

Angles are ZYX roll-pitch-yaw (`rotations.quat_to_rpy`), unwrapped over time so that a turning clip
has no 2*pi jumps for the tokenizer to learn. Keypoint positions and rotations are in the world
frame of the (canonicalised) clip: `canonicalize` moves the first frame's root to the xy origin and
turns it to face +x, as HumanML3D-style pipelines do. `Normalizer` holds dataset mean/std.
Functions take one clip (T, ...) and are written in jnp, so they jit; vmap over padded batches.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from jaxschur.robot import rotations as R
from jaxschur.robot.constants import NUM_DOF
from jaxschur.robot.keypoints import NUM_KEYPOINTS

N = NUM_KEYPOINTS


@dataclasses.dataclass(frozen=True)
class FrameLayout:
    """Where each part sits in a frame vector."""

    name: str
    keypoints: bool

    @property
    def dim(self) -> int:
        return 6 + NUM_DOF + (6 * N if self.keypoints else 0)

    @property
    def slices(self) -> dict[str, slice]:
        s = {"root_pos": slice(0, 3), "root_rpy": slice(3, 6), "dof": slice(6, 6 + NUM_DOF)}
        if self.keypoints:
            k0 = 6 + NUM_DOF
            s["kpos"] = slice(k0, k0 + 3 * N)
            s["krpy"] = slice(k0 + 3 * N, k0 + 6 * N)
        return s


FULL = FrameLayout("full", keypoints=True)  # 137
NAIVE = FrameLayout("naive", keypoints=False)  # 35
LAYOUTS = {"full": FULL, "naive": NAIVE}
FRAME_DIM = FULL.dim


def pack(root_pos, root_quat, dof, kpos=None, kquat=None, layout: FrameLayout = FULL):
    """One clip's parts -> frames (T, E).

    Args:
      root_pos (T, 3), root_quat (T, 4 wxyz), dof (T, 29), kpos (T, N, 3), kquat (T, N, 4).
    """
    T = root_pos.shape[0]
    assert root_pos.shape == (T, 3) and root_quat.shape == (T, 4) and dof.shape == (T, NUM_DOF), (
        root_pos.shape, root_quat.shape, dof.shape)  # fmt: skip
    parts = [root_pos, R.unwrap(R.quat_to_rpy(root_quat), axis=0), dof]
    if layout.keypoints:
        assert kpos.shape == (T, N, 3) and kquat.shape == (T, N, 4), (kpos.shape, kquat.shape)
        parts += [kpos.reshape(T, 3 * N), R.unwrap(R.quat_to_rpy(kquat), axis=0).reshape(T, 3 * N)]  # (T, 3N)
    return jnp.concatenate([jnp.asarray(p, jnp.float32) for p in parts], axis=-1)


def unpack(frames, layout: FrameLayout = FULL) -> dict:
    """Frames (T, E) -> dict of root_pos (T,3), root_quat (T,4), dof (T,29)[, kpos (T,N,3), kquat (T,N,4)]."""
    T, E = frames.shape
    assert E == layout.dim, f"{layout.name} frames have {layout.dim} features, got {E}"
    s = layout.slices
    out = {
        "root_pos": frames[:, s["root_pos"]],
        "root_quat": R.rpy_to_quat(frames[:, s["root_rpy"]]),
        "dof": frames[:, s["dof"]],
    }
    if layout.keypoints:
        out["kpos"] = frames[:, s["kpos"]].reshape(T, N, 3)  # (T, N, 3)
        out["kquat"] = R.rpy_to_quat(frames[:, s["krpy"]].reshape(T, N, 3))  # (T, N, 4)
    return out


def canonicalize(root_pos, root_quat, kpos=None, kquat=None):
    """Move the clip so frame 0's root is at the xy origin and heads along +x (height kept).

    Shapes as `pack`. Returns the same tuple, transformed.
    """
    yaw0 = R.heading(root_quat[0])
    turn = R.yaw_quat(-yaw0)  # (4,)
    origin = root_pos[0] * jnp.array([1.0, 1.0, 0.0], root_pos.dtype)

    def move_pos(p):
        shifted = p - origin.reshape((1,) * (p.ndim - 1) + (3,))
        return R.quat_rotate(jnp.broadcast_to(turn, p.shape[:-1] + (4,)), shifted)

    def move_rot(q):
        return R.quat_mul(jnp.broadcast_to(turn, q.shape), q)

    out = (move_pos(root_pos), move_rot(root_quat))
    if kpos is not None:
        out += (move_pos(kpos), move_rot(kquat))
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class Normalizer:
    """Per-feature mean and std of a dataset's frames. `std` is floored so constant features stay finite."""

    mean: np.ndarray  # (E,)
    std: np.ndarray  # (E,)

    @classmethod
    def fit(cls, frames, min_std: float = 1e-3) -> Normalizer:
        """frames: (T_total, E) array, or a list of (T_i, E) clips."""
        if isinstance(frames, (list, tuple)):
            frames = np.concatenate([np.asarray(f) for f in frames], axis=0)
        frames = np.asarray(frames, np.float64)
        return cls(frames.mean(0).astype(np.float32), np.maximum(frames.std(0), min_std).astype(np.float32))

    def _stats(self, x):
        shape = (1,) * (x.ndim - 1) + (-1,)  # explicit broadcast over leading axes
        return self.mean.reshape(shape), self.std.reshape(shape)

    def normalize(self, frames):
        """frames (..., E) -> standardised (..., E)."""
        mean, std = self._stats(frames)
        return (frames - mean) / std

    def denormalize(self, z):
        mean, std = self._stats(z)
        return z * std + mean

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"mean": np.asarray(self.mean), "std": np.asarray(self.std)}

    @classmethod
    def from_arrays(cls, d) -> Normalizer:
        return cls(np.asarray(d["mean"], np.float32), np.asarray(d["std"], np.float32))

    def save(self, path):
        """Atomically write mean and std as one .npz."""
        from jaxschur.core.io import atomic_write

        def write(tmp):
            with open(tmp, "wb") as f:  # a file object: np.savez would append ".npz" to a path
                np.savez(f, **self.to_arrays())

        return atomic_write(path, write)

    @classmethod
    def load(cls, path) -> Normalizer:
        from jaxschur.core.io import read_npz

        d = read_npz(path, "normaliser .npz", "save it again with Normalizer.save")
        if not {"mean", "std"} <= set(d) or d["mean"].shape != d["std"].shape or d["mean"].ndim != 1:
            raise ValueError(f"{path}: a normaliser .npz holds 1-d 'mean' and 'std' of one shape, got "
                             f"{ {k: v.shape for k, v in d.items()} }; save it again with Normalizer.save")  # fmt: skip
        try:
            return cls.from_arrays(d)
        except (TypeError, ValueError) as e:  # non-numeric arrays
            raise ValueError(f"{path}: 'mean'/'std' are not numbers ({e}); save it again with Normalizer.save") from e
