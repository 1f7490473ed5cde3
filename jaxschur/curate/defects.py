"""Defects of a human clip that a tracker rolls through: it cannot see them, so curation finds them in
the human stream itself. A tracker keeps balance through a capture that froze for a few frames, a
burst of pose-estimation jitter, a clip played too fast or an arm that passes through the chest: the
rollout smooths them away and the clip would be kept with its physics trajectory. Each check is a
measure of the joints (T, 22, 3), SMPL order, metres, z up) against a threshold in physical units, so
it reads the same at any frame rate:

- `frozen_frames`: FROZEN_STEPS or more consecutive frames in which no joint moves more than
  FROZEN_M: a capture that dropped frames and held the last pose (people are never that still).
- `jitter`: a joint's acceleration (second difference x fps^2) above JITTER_ACC somewhere in the clip.
- `too_fast`: the 90th percentile over frames of the fastest-accelerating joint above FAST_ACC: the
  whole clip moves harder than people do (a clip played back faster than it was captured).
- `arm_through_torso`: a forearm within ARM_TORSO_M of the spine (pelvis to neck) for at least 2% of
  the clip: inside the chest or belly, not in front of it.

Legs that pass through each other (the synthesiser's other self-intersection) have no check: the
left ankle's side of the pelvis separates them on synthetic clips, but real walks that turn put an
ankle 0.15-0.5 m "across" (the pelvis turns over planted feet), and the shanks' nearest distance
overlaps clean clips whose feet pass close.

The thresholds were set on a 2 h synthetic store of seed 2 (its tagged defects against its clean
clips), checked against the real-motion set (`assets/real_motion.json`: no real clip is flagged) and
are scored on another seed by `experiments.curation_filter`.
"""

from __future__ import annotations

import numpy as np

from jaxschur.human.skeleton import JOINT_NAMES

FROZEN_M = 1e-5
FROZEN_STEPS = 3
JITTER_ACC = 300.0  # m/s^2
FAST_ACC = 130.0  # m/s^2
ARM_TORSO_M = 0.12

_J = {n: i for i, n in enumerate(JOINT_NAMES)}
_SPINE = [_J[k] for k in ("pelvis", "spine1", "spine2", "spine3", "neck")]
_ELBOWS, _WRISTS = [_J["l_elbow"], _J["r_elbow"]], [_J["l_wrist"], _J["r_wrist"]]
_FOREARM = np.array([0.25, 0.5, 0.75, 1.0])  # points along each forearm, elbow (0) to wrist (1)


def measures(joints: np.ndarray, fps: float) -> dict[str, float]:
    """The checks' measures of one clip: frozen_steps (longest run), max_acc and p90_acc (m/s^2),
    arm_torso_m (2nd percentile over frames of the nearest forearm-spine distance)."""
    P = np.asarray(joints, np.float64)
    if P.ndim != 3 or P.shape[1:] != (len(JOINT_NAMES), 3):
        raise ValueError(f"joints must be (T, {len(JOINT_NAMES)}, 3), got {P.shape}")
    out = {"frozen_steps": 0.0, "max_acc": 0.0, "p90_acc": 0.0}
    if len(P) >= 2:
        still = np.sqrt(((P[1:] - P[:-1]) ** 2).sum(-1)).max(-1) < FROZEN_M
        out["frozen_steps"] = float(_longest_run(still))
    if len(P) >= 3:
        acc = np.sqrt(((P[2:] - 2 * P[1:-1] + P[:-2]) ** 2).sum(-1)).max(-1) * fps**2  # (T - 2,)
        out["max_acc"], out["p90_acc"] = float(acc.max()), float(np.percentile(acc, 90))
    elbow, wrist = P[:, _ELBOWS], P[:, _WRISTS]  # (T, 2, 3)
    q = (elbow[:, :, None] + _FOREARM[:, None] * (wrist - elbow)[:, :, None]).reshape(len(P), -1, 3)  # (T, 8, 3)
    a, b = P[:, _SPINE[:-1]], P[:, _SPINE[1:]]  # (T, 4, 3): the spine's segments
    near = _segment_distance(q[:, :, None], a[:, None], b[:, None]).min((1, 2))  # (T,)
    out["arm_torso_m"] = float(np.percentile(near, 2))
    return out


def find_defects(joints: np.ndarray, fps: float) -> list[str]:
    """The names of the checks a clip fails (empty: none found)."""
    m = measures(joints, fps)
    found = {
        "frozen_frames": m["frozen_steps"] >= FROZEN_STEPS,
        "jitter": m["max_acc"] > JITTER_ACC,
        "too_fast": m["p90_acc"] > FAST_ACC,
        "arm_through_torso": m["arm_torso_m"] < ARM_TORSO_M,
    }
    return [k for k, v in found.items() if v]


def _longest_run(flags: np.ndarray) -> int:
    """The longest run of True in a 1-d bool array."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], flags.astype(np.int8), [0]])))  # run starts, ends
    return int((edges[1::2] - edges[0::2]).max(initial=0))


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of points p (..., 3) from segments a-b (..., 3), broadcast."""
    ab, ap = b - a, p - a
    t = np.clip(np.einsum("...i,...i->...", ap, ab) / np.maximum(np.einsum("...i,...i->...", ab, ab), 1e-12), 0, 1)
    d = ap - t[..., None] * ab
    return np.sqrt(np.einsum("...i,...i->...", d, d))
