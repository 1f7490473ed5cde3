"""The robot-motion file every stage reads and writes, and imports from other G1 motion layouts.

A motion is an `.npz` anyone can open with numpy alone (`np.load(path)`, no pickle):

    fps              ()          frames per second
    joint_names      (29,)       str, Menagerie order
    root_pos         (T, 3)      pelvis position, metres, z up
    root_quat        (T, 4)      pelvis rotation, wxyz
    dof_pos          (T, 29)     hinge angles, radians
    keypoint_names   (17,)       str, Human3.6M order
    keypoint_pos     (T, 17, 3)  virtual keypoint positions (world)
    keypoint_quat    (T, 17, 4)  virtual keypoint rotations (world, wxyz)
    text             (K,)        optional captions

Keypoints always equal our FK of the root and DoF in the same file: constructors recompute them
(`Motion.from_qpos`), and `fk_error` measures any drift in a file written elsewhere. Imports cover
a `(T, 36)` MuJoCo qpos array, the CSV of Unitree's retargeted LAFAN1 G1 data (root xyz, root
quaternion x y z w, 29 DoF, 30 fps, no header) and BeyondMimic-style `.npz` files (the layout
`robot/export.py` writes, which imports this module and not the other way round).
"""

from __future__ import annotations

import dataclasses
import functools
import io
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxschur.core.compile_cache import persistent
from jaxschur.core.io import atomic_write_bytes
from jaxschur.core.timeseries import resample_linear
from jaxschur.robot import constants as C
from jaxschur.robot import rotations as R
from jaxschur.robot.keypoints import KEYPOINT_NAMES, NUM_KEYPOINTS, keypoint_fk
from jaxschur.robot.kinematics import map_in_chunks

REQUIRED_KEYS = (
    "fps",
    "joint_names",
    "root_pos",
    "root_quat",
    "dof_pos",
    "keypoint_names",
    "keypoint_pos",
    "keypoint_quat",
)
FK_CHUNK = 256  # frames per FK call: one compiled shape serves every clip length


class MotionFileError(ValueError):
    """A motion file or array that cannot be used; the message names the file and the problem."""


@dataclasses.dataclass(frozen=True, eq=False)
class Motion:
    fps: float
    root_pos: np.ndarray  # (T, 3)
    root_quat: np.ndarray  # (T, 4)
    dof_pos: np.ndarray  # (T, 29)
    keypoint_pos: np.ndarray  # (T, N, 3)
    keypoint_quat: np.ndarray  # (T, N, 4)
    text: tuple[str, ...] = ()

    @property
    def num_frames(self) -> int:
        return int(self.root_pos.shape[0])

    @property
    def duration(self) -> float:
        return self.num_frames / self.fps

    @property
    def qpos(self) -> np.ndarray:
        """(T, 36) MuJoCo qpos."""
        return np.concatenate([self.root_pos, self.root_quat, self.dof_pos], axis=-1).astype(np.float32)

    @classmethod
    def from_qpos(cls, qpos, fps: float = C.DEFAULT_FPS, text=()) -> Motion:
        """(T, 36) qpos -> Motion with keypoints filled by FK (root quaternions normalised)."""
        qpos = np.asarray(qpos, np.float32)
        _check(qpos.ndim == 2 and qpos.shape[1] == C.QPOS_SIZE, f"qpos must be (T, {C.QPOS_SIZE}), got {qpos.shape}")
        _check(qpos.shape[0] >= 1, "qpos has no frames")
        _check(bool(np.isfinite(qpos).all()), f"qpos has {int((~np.isfinite(qpos)).sum())} non-finite values")
        quat = qpos[:, 3:7]
        norm = np.linalg.norm(quat, axis=-1, keepdims=True)
        _check(bool((norm > 1e-6).all()), "a root quaternion is zero")
        qpos = np.concatenate([qpos[:, :3], quat / norm, qpos[:, 7:]], axis=-1)
        kpos, kquat = keypoints_for(qpos)
        return cls(float(fps), qpos[:, :3], qpos[:, 3:7], qpos[:, 7:], kpos, kquat, _as_text(text))

    def with_text(self, text) -> Motion:
        return dataclasses.replace(self, text=_as_text(text))

    def validate(self, where: str = "motion") -> Motion:
        T = self.num_frames
        _check(np.isfinite(self.fps) and self.fps > 0, f"{where}: fps must be positive, got {self.fps}")
        expected = {
            "root_pos": (T, 3),
            "root_quat": (T, 4),
            "dof_pos": (T, C.NUM_DOF),
            "keypoint_pos": (T, NUM_KEYPOINTS, 3),
            "keypoint_quat": (T, NUM_KEYPOINTS, 4),
        }
        _check(T >= 1, f"{where}: no frames")
        for key, shape in expected.items():
            arr = getattr(self, key)
            _check(arr.shape == shape, f"{where}: '{key}' has shape {arr.shape}, expected {shape}")
            bad = ~np.isfinite(arr)
            if bad.any():
                frame = int(np.argwhere(bad)[0][0])
                raise MotionFileError(
                    f"{where}: '{key}' has {int(bad.sum())} non-finite values (first at frame {frame})"
                )
        qn = np.linalg.norm(self.root_quat, axis=-1)
        _check(
            bool(np.all(np.abs(qn - 1) < 1e-3)),
            f"{where}: 'root_quat' is not unit (norms {qn.min():.4f}..{qn.max():.4f})",
        )
        return self

    def limit_violations(self, tol: float = 1e-3) -> int:
        """Number of (frame, joint) entries outside the G1 joint limits."""
        lo, hi = C.JOINT_LIMITS[:, 0] - tol, C.JOINT_LIMITS[:, 1] + tol
        return int(((self.dof_pos < lo[None]) | (self.dof_pos > hi[None])).sum())

    def fk_error(self) -> tuple[float, float]:
        """Max keypoint position (m) and rotation (rad) difference from FK of this file's root and DoF."""
        kpos, kquat = keypoints_for(self.qpos)
        pos_err = float(np.abs(kpos - self.keypoint_pos).max())
        rot_err = float(
            np.asarray(R.quat_angle(jnp.asarray(kquat), jnp.asarray(self.keypoint_quat, jnp.float32))).max()
        )
        return pos_err, rot_err

    def slice(self, start: int, stop: int) -> Motion:
        sl = np.s_[start:stop]
        return dataclasses.replace(
            self,
            root_pos=self.root_pos[sl],
            root_quat=self.root_quat[sl],
            dof_pos=self.dof_pos[sl],
            keypoint_pos=self.keypoint_pos[sl],
            keypoint_quat=self.keypoint_quat[sl],
        )


def _check(cond, message: str) -> None:
    if not cond:
        raise MotionFileError(message)


def _as_text(text) -> tuple[str, ...]:
    if text is None:
        return ()
    if isinstance(text, str):
        return (text,) if text else ()
    return tuple(str(t) for t in np.asarray(text).reshape(-1))


@functools.cache
def _keypoint_fk_batch():
    return persistent(jax.jit(jax.vmap(keypoint_fk)), static_argnums=(), name="robot.motion.keypoint_fk_batch")


def keypoints_for(qpos) -> tuple[np.ndarray, np.ndarray]:
    """qpos (T, 36) -> keypoint positions (T, N, 3) and rotations (T, N, 4), by our FK.

    Frames go through in fixed chunks of `FK_CHUNK`, so clips of any length reuse one compiled function.
    """

    kpos, kquat = map_in_chunks(_keypoint_fk_batch(), np.asarray(qpos, np.float32), FK_CHUNK)
    return kpos.astype(np.float32), kquat.astype(np.float32)


# ----------------------------------------------------------------------------- file I/O


def save_motion(path, motion: Motion) -> Path:
    """Validate and write a motion `.npz` atomically."""
    path = Path(path)
    motion.validate(str(path))
    buf = io.BytesIO()
    arrays = dict(
        fps=np.float32(motion.fps),
        joint_names=np.array(C.JOINT_NAMES),
        root_pos=motion.root_pos.astype(np.float32),
        root_quat=motion.root_quat.astype(np.float32),
        dof_pos=motion.dof_pos.astype(np.float32),
        keypoint_names=np.array(KEYPOINT_NAMES),
        keypoint_pos=motion.keypoint_pos.astype(np.float32),
        keypoint_quat=motion.keypoint_quat.astype(np.float32),
    )
    if motion.text:
        arrays["text"] = np.array(motion.text)
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())
    return path


def load_motion(path) -> Motion:
    """Read and validate a motion `.npz`; a `MotionFileError` names the file and what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise MotionFileError(f"{path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as e:  # zip/format errors, pickled objects
        raise MotionFileError(f"{path}: not a readable .npz ({type(e).__name__}: {e})") from e
    missing = [k for k in REQUIRED_KEYS if k not in data]
    _check(not missing, f"{path}: missing key(s) {missing}; a motion file needs {list(REQUIRED_KEYS)}")
    names = tuple(str(n) for n in data["joint_names"])
    _check(names == C.JOINT_NAMES, f"{path}: 'joint_names' differ from the G1's 29 joints in Menagerie order")
    knames = tuple(str(n) for n in data["keypoint_names"])
    _check(knames == KEYPOINT_NAMES, f"{path}: 'keypoint_names' differ from the 17 keypoints {KEYPOINT_NAMES}")
    _check(np.asarray(data["fps"]).size == 1, f"{path}: 'fps' must be a scalar")
    arrays = {}
    for k in ("root_pos", "root_quat", "dof_pos", "keypoint_pos", "keypoint_quat"):
        a = data[k]
        _check(np.issubdtype(a.dtype, np.number), f"{path}: '{k}' is not numeric (dtype {a.dtype})")
        arrays[k] = a.astype(np.float32)
    motion = Motion(fps=float(np.asarray(data["fps"]).reshape(())), text=_as_text(data.get("text")), **arrays)
    return motion.validate(str(path))


# ----------------------------------------------------------------------------- imports

IMPORT_FORMATS = ("qpos", "g1csv", "beyondmimic")


def _read_table(path: Path) -> np.ndarray:
    suffix = path.suffix.lower()
    if suffix in (".npy", ".npz"):
        try:
            return _read_array_file(path, suffix)
        except MotionFileError:
            raise
        except Exception as e:  # truncated / corrupt npy or zip, pickled objects
            raise MotionFileError(
                f"{path}: not a readable {suffix} ({type(e).__name__}: {' '.join(str(e).split())}); "
                "write it with numpy.save / numpy.savez"
            ) from e
    delim = "," if suffix == ".csv" else None
    try:
        return np.loadtxt(path, delimiter=delim, dtype=np.float64, ndmin=2)
    except ValueError as e:
        raise MotionFileError(f"{path}: not a numeric table ({' '.join(str(e).split())})") from e


def _read_array_file(path: Path, suffix: str) -> np.ndarray:
    if suffix == ".npy":
        return np.load(path, allow_pickle=False)
    with np.load(path, allow_pickle=False) as z:
        if "qpos" in z.files:
            return z["qpos"]
        if len(z.files) == 1:
            return z[z.files[0]]
        raise MotionFileError(f"{path}: .npz holds {z.files}; name the array 'qpos'")


def import_motion(path, fmt: str, fps: float | None = None, text=()) -> Motion:
    """Read robot motion in another layout and return a Motion with FK keypoints.

    fmt: "qpos" — (T, 36) MuJoCo qpos (root xyz, quat wxyz, 29 DoF) in .npy/.npz/.csv/.txt;
         "g1csv" — Unitree's LAFAN1 G1 CSV (root xyz, quat x y z w, 29 DoF), 30 fps by default;
         "beyondmimic" — BeyondMimic-style motion .npz (as robot/export.py writes it), at the fps it names.
    """
    path = Path(path)
    if fmt not in IMPORT_FORMATS:
        raise MotionFileError(f"unknown import format {fmt!r}; choose from {IMPORT_FORMATS}")
    if not path.is_file():
        raise MotionFileError(f"{path}: no such file")
    if fmt == "beyondmimic":  # carries its own fps (50 Hz as exported)
        return import_beyondmimic(path, text=text)
    raw = _read_table(path)
    _check(
        np.issubdtype(raw.dtype, np.number),
        f"{path}: the table is not numeric (dtype {raw.dtype}); give (T, {C.QPOS_SIZE}) numbers",
    )
    table = np.asarray(raw, np.float64)
    _check(
        table.ndim == 2 and table.shape[1] == C.QPOS_SIZE,
        f"{path}: expected a (T, {C.QPOS_SIZE}) table for format {fmt!r}, got shape {table.shape}",
    )
    if fmt == "g1csv":
        table = np.concatenate([table[:, :3], table[:, [6, 3, 4, 5]], table[:, 7:]], axis=1)  # xyzw -> wxyz
    bad = ~np.isfinite(table)
    _check(
        not bad.any(),
        f"{path}: {int(bad.sum())} non-finite values (first at frame {int(np.argwhere(bad)[0][0]) if bad.any() else 0})",
    )
    qpos = table.copy()
    qpos[:, 3:7] = R.quat_continuous(qpos[:, 3:7])
    try:
        return Motion.from_qpos(qpos, fps=fps or C.DEFAULT_FPS, text=text)
    except MotionFileError as e:
        raise MotionFileError(f"{path}: {e}") from None


def import_beyondmimic(path, text=()) -> Motion:
    """BeyondMimic-style .npz -> Motion at its own fps (root from body 0, joints from joint_pos)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except Exception as e:  # OSError, zipfile.BadZipFile, EOFError, npy format errors, pickled objects
        raise MotionFileError(
            f"{path}: not a readable .npz ({type(e).__name__}: {' '.join(str(e).split())}); "
            "write it with `motion export --format beyondmimic`"
        ) from e
    missing = {"fps", "joint_pos", "body_pos_w", "body_quat_w"} - set(d)
    if missing:
        raise MotionFileError(f"{path}: a BeyondMimic motion needs {sorted(missing)}")
    names = np.asarray(d.get("joint_names", C.JOINT_NAMES)).reshape(-1)
    if [str(n) for n in names] != list(C.JOINT_NAMES):
        raise MotionFileError(f"{path}: joint order differs from the G1's Menagerie order; reorder joint_pos first")
    jp, bp, bq = (np.asarray(d[k]) for k in ("joint_pos", "body_pos_w", "body_quat_w"))
    fps = np.asarray(d["fps"]).reshape(-1)
    if not all(np.issubdtype(a.dtype, np.number) for a in (jp, bp, bq, fps)):
        raise MotionFileError(f"{path}: fps, joint_pos, body_pos_w and body_quat_w must be numeric arrays")
    if jp.ndim != 2 or jp.shape[1] != C.NUM_DOF:
        raise MotionFileError(f"{path}: joint_pos must be (T, {C.NUM_DOF}), got {jp.shape}")
    T = jp.shape[0]
    if bp.ndim != 3 or bp.shape[0] != T or bp.shape[1] < 1 or bp.shape[2] != 3 or bq.shape != bp.shape[:2] + (4,):
        raise MotionFileError(
            f"{path}: body_pos_w / body_quat_w must be ({T}, nb, 3) / ({T}, nb, 4), got {bp.shape} / {bq.shape}"
        )
    if fps.size != 1 or not fps[0] > 0:
        raise MotionFileError(f"{path}: fps must be one positive number, got {fps.tolist()}")
    qpos = np.concatenate([bp[:, 0], bq[:, 0], jp], axis=1).astype(np.float64)
    try:
        return Motion.from_qpos(qpos, fps=float(fps[0]), text=text)
    except MotionFileError as e:
        raise MotionFileError(f"{path}: {e}") from None


def resample(motion: Motion, fps: float) -> Motion:
    """Resample to a new frame rate: linear for positions and angles, normalised lerp (nlerp) on the
    sign-aligned root quaternions, keypoints recomputed by FK."""
    if abs(fps - motion.fps) < 1e-9:
        return motion
    q = motion.qpos.astype(np.float64)
    q[:, 3:7] = R.quat_continuous(q[:, 3:7])
    return Motion.from_qpos(resample_linear(q, motion.fps, fps), fps=fps, text=motion.text)
