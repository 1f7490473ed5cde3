"""Table I's "human motion" ablation: a tokenizer trained on human joints, scored after retargeting.

The human frame is written as the robot's is (`robot.representation`; its layout `HUMAN` is in
`tokenizer.layouts`, which the frame sets read without this module): 69 numbers, the pelvis's ground
step since the previous frame in that frame's heading frame (2), its heading change (1), and the 22
joint positions relative to the pelvis's ground point in the heading frame (66, heights kept); the
heading is the direction the hips face. `unpack_joints` integrates from the first frame it is given,
so a clip or a window comes back canonical (`canonical_joints`: first pelvis at the xy origin,
facing +x). The tokenizer is the same network with in_dim 69. Scoring (paper Sec. V-B, "directly
training on human motion and subsequently applying retargeting to robot motion for evaluation"):
every non-overlapping test window is decoded, and both the original and the decoded window go through
the same retargeting (#5, calibrated per window); MPJPE / MPKPE compare the two robot motions' FK body
and keypoint positions per window, L1 their 137-d frames normalised with the robot train statistics.
Both sides share the retargeter, so the numbers measure what the tokenizer loses, seen through the robot.
"""

from __future__ import annotations

import numpy as np

from jaxschur.dataset.store import DatasetStore
from jaxschur.human.skeleton import HumanClip
from jaxschur.retarget.pipeline import RetargetConfig, retarget_clips
from jaxschur.robot.representation import FULL, Normalizer, pack
from jaxschur.tokenizer import conv, run
from jaxschur.tokenizer import metrics as M
from jaxschur.tokenizer.data import FrameSet, eval_windows
from jaxschur.tokenizer.layouts import HUMAN, NUM_JOINTS
from jaxschur.tokenizer.train import framesets_from_store, train_run


def _heading(joints) -> np.ndarray:
    """(T, J, 3) -> (T,) the yaw the hips face (left hip - right hip points to +y when facing +x)."""
    across = joints[:, 1, :2] - joints[:, 2, :2]
    return np.arctan2(-across[:, 0], across[:, 1])


def _turn(yaw, v) -> np.ndarray:
    """Rotate ground vectors v (..., 2) by yaw (broadcast over v's leading axes) about +z."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], axis=-1)


def canonical_joints(joints) -> np.ndarray:
    """(T, 22, 3) -> the same clip with frame 0's pelvis at the xy origin, facing +x (yaw from the hips)."""
    j = np.asarray(joints, np.float64)
    yaw = _heading(j[:1])[0]
    ground = _turn(-yaw, j[..., :2] - j[0, 0, :2])
    return np.concatenate([ground, j[..., 2:]], axis=-1).astype(np.float32)


def pack_joints(joints) -> np.ndarray:
    """(T, 22, 3) joints -> (T, 69) frames (module docstring); any shift or turn of the clip gives the same."""
    j = np.asarray(joints, np.float64)
    T = j.shape[0]
    assert j.ndim == 3 and j.shape[1:] == (NUM_JOINTS, 3), j.shape
    yaw = np.unwrap(_heading(j))  # (T,)
    step = np.zeros((T, 2))
    step[1:] = _turn(-yaw[:-1], j[1:, 0, :2] - j[:-1, 0, :2])  # (T - 1, 2) in the previous heading frame
    dyaw = np.concatenate([[0.0], np.diff(yaw)])
    local = np.concatenate([_turn(-yaw[:, None], j[..., :2] - j[:, :1, :2]), j[..., 2:]], axis=-1)  # (T, 22, 3)
    return np.concatenate([step, dyaw[:, None], local.reshape(T, -1)], axis=-1).astype(np.float32)


def unpack_joints(frames) -> np.ndarray:
    """(T, 69) frames -> (T, 22, 3) joints, integrated from frames[0] (its pelvis at the xy origin facing
    +x; frames[0]'s step and heading change are not used)."""
    f = np.asarray(frames, np.float64)
    T = f.shape[0]
    assert f.ndim == 2 and f.shape[1] == HUMAN.dim, f.shape
    yaw = np.concatenate([[0.0], np.cumsum(f[1:, 2])])  # (T,)
    xy = np.concatenate([np.zeros((1, 2)), np.cumsum(_turn(yaw[:-1], f[1:, :2]), axis=0)])  # (T, 2)
    local = f[:, 3:].reshape(T, NUM_JOINTS, 3)
    ground = _turn(yaw[:, None], local[..., :2]) + xy[:, None]
    return np.concatenate([ground, local[..., 2:]], axis=-1).astype(np.float32)


def human_frameset(
    store, split: str = "train", fraction: float | None = None, normalizer: Normalizer | None = None
) -> FrameSet:
    """Human joints of a store's clips that also have a robot stream (the same clips as the robot route)."""

    opened = not isinstance(store, DatasetStore)
    store = DatasetStore.open(store) if opened else store
    try:
        records = store.clips(split=split, fraction=fraction, stream="robot")
        if not records:
            raise ValueError(f"{store.root}: no retargeted clips in split {split!r}")
        clips = [pack_joints(store.load_human(r.id).joints) for r in records]
        return FrameSet.from_frames(clips, [r.id for r in records], HUMAN, normalizer, split)
    finally:
        if opened:
            store.close()


def _robot_frames(motion) -> np.ndarray:
    """A retargeted Motion -> (T, 137) frames in its own world frame (no re-canonicalisation)."""
    return np.asarray(
        pack(motion.root_pos, motion.root_quat, motion.dof_pos, motion.keypoint_pos, motion.keypoint_quat, layout=FULL),
        np.float32,
    )


def evaluate_human_route(
    cfg,
    params,
    qstate,
    test: FrameSet,
    robot_normalizer: Normalizer,
    window: int = 64,
    max_windows: int | None = None,
    retarget_cfg=None,
) -> dict:
    """Decode the human test windows, retarget original and decoded alike, compare on the robot.

    Returns {"mpjpe", "mpkpe" (m), "l1" (robot frames, robot train statistics), "usage", "windows"}.
    """

    assert test.layout.dim == HUMAN.dim, test.layout
    windows, ids = eval_windows(test, window)
    if max_windows is not None:
        windows, ids = windows[:max_windows], ids[:max_windows]
    if windows.shape[0] == 0:
        raise ValueError(f"split {test.split!r} has no clip of at least {window} frames")
    recon, indices = run.reconstruct_windows(cfg, params, qstate, windows)
    N = windows.shape[0]
    raw = np.asarray(test.normalizer.denormalize(np.concatenate([windows, recon])), np.float32)  # (2N, W, 69)
    joints = np.stack([unpack_joints(w) for w in raw])  # (2N, W, 22, 3), each window from its first frame
    clips = [HumanClip(joints=j, clip_id=f"w{i}") for i, j in enumerate(joints)]
    rcfg = retarget_cfg or RetargetConfig(lanes=min(len(clips), 4096))
    motions = [r.motion for r in retarget_clips(clips, rcfg)]
    orig = np.stack([_robot_frames(m) for m in motions[:N]])  # (N, W, 137)
    dec = np.stack([_robot_frames(m) for m in motions[N:]])
    mpjpe, mpkpe, _ = M.per_frame_errors(orig, dec, FULL)
    l1 = M.l1(robot_normalizer.normalize(orig), robot_normalizer.normalize(dec))
    return {
        "mpjpe": float(mpjpe.mean()),
        "mpkpe": float(mpkpe.mean()),
        "l1": l1,
        "usage": M.usage(indices, conv.num_codes(cfg)),
        "windows": int(N),
        "frames": int(N * window),
    }


def train_human_run(
    tcfg,
    store,
    out_dir,
    fraction: float | None = None,
    data: dict | None = None,
    final_windows: int | None = None,
    resume: bool = True,
) -> dict:
    """Train a tokenizer on the store's human joints (`human_frameset`) into a run directory.

    Periodic evaluation: the human-frame L1 on the test windows (cheap). Final metrics: the robot-side
    scores of `evaluate_human_route` (every window retargeted twice; `final_windows` caps them)."""
    train = human_frameset(store, "train", fraction)
    test = human_frameset(store, "test", normalizer=train.normalizer)
    robot_norm = framesets_from_store(store, "full", None)[0].normalizer
    model, window = tcfg.model, tcfg.window
    if model.in_dim != HUMAN.dim:
        raise ValueError(f"a human-motion tokenizer reads {HUMAN.dim}-d frames; its model has in_dim {model.in_dim}")

    def score(params, qstate, max_windows):
        if max_windows is not None:  # periodic: the human-frame L1, cheap
            w, _ = eval_windows(test, window)
            w = w[:max_windows]
            return {"human_l1": M.l1(w, run.reconstruct_windows(model, params, qstate, w)[0])}
        return evaluate_human_route(model, params, qstate, test, robot_norm, window, max_windows=final_windows)

    return train_run(tcfg, train, out_dir, test, data=data, score=score, resume=resume)


def human_frames_of(store, clip_id: str) -> np.ndarray:
    """One clip's human frames (T, 69), what a human-motion tokenizer encodes."""
    return pack_joints(store.load_human(clip_id).joints)


def frames_to_human_clip(frames, fps: float = 30.0, text=()):
    """Decoded human frames (T, 69) -> a canonical `HumanClip` (the human route's generated motion)."""

    joints = unpack_joints(frames)
    return HumanClip(joints=joints, fps=fps, captions=tuple(text) if not isinstance(text, str) else (text,))
