"""The per-frame motion representation of SCHUR (paper Sec. IV-B) and its naive ablation.

    e = concat(root 6, dof 29, kpos 17x3, krpy 17x3)  -> E = 137
    naive = concat(root 6, dof 29)                     -> E = 35

The paper's frame holds the root's position and roll-pitch-yaw and the keypoints' poses in the world
frame. Ours keeps the 137 numbers and their meaning per frame, but writes what depends on where the
robot stands and which way it faces relative to the root's heading, as HumanML3D's representation
does (Guo et al. 2022), so every frame is invariant to a shift and a turn of the clip:

    root  = (dx, dy, z, roll, pitch, dyaw): the root's ground displacement since the previous frame in
            that frame's heading frame, its height, its roll and pitch (ZYX, relative to the heading
            by construction) and its heading change since the previous frame (0 at a clip's first
            frame);
    kpos  = keypoint positions relative to the root's ground point, in the root's heading frame
            (heights kept);
    krpy  = keypoint roll-pitch-yaw relative to the root's heading, unwrapped over time.

Departure, and why: with world positions a convolutional tokenizer must spend its codes on where
the robot is (a clip's root spans metres, so a small normalised error is centimetres, and a model
applied to a sequence longer than its windows meets positions it never saw). `unpack` integrates
the heading changes and displacements from the first frame of whatever it is given, so a clip or a
window comes back canonical (`canonicalize`: first frame's root at the xy origin, facing +x), the
frame the metrics compare in. Functions take one clip (T, ...) in jnp, so they jit; vmap over
padded batches. `Normalizer` holds dataset mean/std.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from jaxschur.core.io import atomic_write, read_npz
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
        """root (dx, dy, z, roll, pitch, dyaw), dof, and with keypoints kpos, krpy (heading frame)."""
        s = {"root": slice(0, 6), "dof": slice(6, 6 + NUM_DOF)}
        if self.keypoints:
            k0 = 6 + NUM_DOF
            s["kpos"] = slice(k0, k0 + 3 * N)
            s["krpy"] = slice(k0 + 3 * N, k0 + 6 * N)
        return s


FULL = FrameLayout("full", keypoints=True)  # 137
NAIVE = FrameLayout("naive", keypoints=False)  # 35
LAYOUTS = {"full": FULL, "naive": NAIVE}
FRAME_DIM = FULL.dim
FRAME_FORMAT = 2  # what run.json files record; 1 was the world-frame root and keypoints, before the heading frame


def check_frame_format(meta: dict, where) -> None:
    """Refuse a run (its run.json `meta`) trained on frames of another format than `pack` makes."""
    found = int(meta.get("frame_format", 1))
    if found != FRAME_FORMAT:
        raise ValueError(
            f"{where} was trained on motion frames of format {found}; this version packs format "
            f"{FRAME_FORMAT} (root and keypoints in the heading frame, representation.py), so its "
            f"inputs would mean something else: train it again"
        )


def _turn(yaw, v):
    """Rotate ground vectors v (..., 2) by yaw (...) about +z."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], axis=-1)


def pack(root_pos, root_quat, dof, kpos=None, kquat=None, layout: FrameLayout = FULL):
    """One clip's world-frame parts -> frames (T, E) (module docstring). Any shift or turn of the
    whole clip gives the same frames.

    Args:
      root_pos (T, 3), root_quat (T, 4 wxyz), dof (T, 29), kpos (T, N, 3), kquat (T, N, 4).
    """
    T = root_pos.shape[0]
    assert root_pos.shape == (T, 3) and root_quat.shape == (T, 4) and dof.shape == (T, NUM_DOF), (
        root_pos.shape,
        root_quat.shape,
        dof.shape,
    )
    root_pos = jnp.asarray(root_pos, jnp.float32)
    rpy = R.unwrap(R.quat_to_rpy(jnp.asarray(root_quat, jnp.float32)), axis=0)  # (T, 3)
    yaw = rpy[:, 2]  # (T,)
    step = _turn(-yaw[:-1], root_pos[1:, :2] - root_pos[:-1, :2])  # (T - 1, 2) in the previous heading frame
    zero = jnp.zeros((1,), jnp.float32)
    d = jnp.concatenate([jnp.zeros((1, 2), jnp.float32), step], axis=0)  # (T, 2)
    dyaw = jnp.concatenate([zero, jnp.diff(yaw)])  # (T,)
    root = jnp.concatenate([d, root_pos[:, 2:3], rpy[:, :2], dyaw[:, None]], axis=-1)  # (T, 6)
    parts = [root, jnp.asarray(dof, jnp.float32)]
    if layout.keypoints:
        assert kpos.shape == (T, N, 3) and kquat.shape == (T, N, 4), (kpos.shape, kquat.shape)
        kpos = jnp.asarray(kpos, jnp.float32)
        rel = _turn(-yaw[:, None], kpos[..., :2] - root_pos[:, None, :2])  # (T, N, 2)
        local_pos = jnp.concatenate([rel, kpos[..., 2:]], axis=-1)  # (T, N, 3)
        unturn = jnp.broadcast_to(R.yaw_quat(-yaw)[:, None], (T, N, 4))
        local_rpy = R.unwrap(R.quat_to_rpy(R.quat_mul(unturn, jnp.asarray(kquat, jnp.float32))), axis=0)  # (T, N, 3)
        parts += [local_pos.reshape(T, 3 * N), local_rpy.reshape(T, 3 * N)]  # (T, 3N) each
    return jnp.concatenate(parts, axis=-1)


def unpack(frames, layout: FrameLayout = FULL) -> dict:
    """Frames (T, E) -> the canonical motion they describe, integrated from frames[0] (its root at
    the xy origin facing +x; frames[0]'s dx, dy and dyaw are not used): root_pos (T,3), root_quat
    (T,4), dof (T,29)[, kpos (T,N,3), kquat (T,N,4)], all in that world frame."""
    T, E = frames.shape
    assert E == layout.dim, f"{layout.name} frames have {layout.dim} features, got {E}"
    s = layout.slices
    root = frames[:, s["root"]]  # (T, 6)
    yaw = jnp.concatenate([jnp.zeros((1,), frames.dtype), jnp.cumsum(root[1:, 5])])  # (T,)
    step = _turn(yaw[:-1], root[1:, :2])  # (T - 1, 2) world ground displacements
    xy = jnp.concatenate([jnp.zeros((1, 2), frames.dtype), jnp.cumsum(step, axis=0)], axis=0)  # (T, 2)
    out = {
        "root_pos": jnp.concatenate([xy, root[:, 2:3]], axis=-1),
        "root_quat": R.rpy_to_quat(jnp.concatenate([root[:, 3:5], yaw[:, None]], axis=-1)),
        "dof": frames[:, s["dof"]],
    }
    if layout.keypoints:
        local = frames[:, s["kpos"]].reshape(T, N, 3)  # (T, N, 3)
        ground = _turn(yaw[:, None], local[..., :2]) + xy[:, None]  # (T, N, 2)
        out["kpos"] = jnp.concatenate([ground, local[..., 2:]], axis=-1)  # (T, N, 3)
        turn = jnp.broadcast_to(R.yaw_quat(yaw)[:, None], (T, N, 4))
        out["kquat"] = R.quat_mul(turn, R.rpy_to_quat(frames[:, s["krpy"]].reshape(T, N, 3)))  # (T, N, 4)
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

        def write(tmp):
            with open(tmp, "wb") as f:  # a file object: np.savez would append ".npz" to a path
                np.savez(f, **self.to_arrays())

        return atomic_write(path, write)

    @classmethod
    def load(cls, path) -> Normalizer:
        d = read_npz(path, "normaliser .npz", "save it again with Normalizer.save")
        if not {"mean", "std"} <= set(d) or d["mean"].shape != d["std"].shape or d["mean"].ndim != 1:
            raise ValueError(
                f"{path}: a normaliser .npz holds 1-d 'mean' and 'std' of one shape, got "
                f"{ {k: v.shape for k, v in d.items()} }; save it again with Normalizer.save"
            )
        try:
            return cls.from_arrays(d)
        except (TypeError, ValueError) as e:  # non-numeric arrays
            raise ValueError(f"{path}: 'mean'/'std' are not numbers ({e}); save it again with Normalizer.save") from e
