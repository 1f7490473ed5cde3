"""Kinematic captioner: action segments and a caption for a clip that has none, from its joints alone.

`describe(clip)` reads only the 22 joint positions (metres, z up) and returns the detected segments
in time order, each labelled from `VOCABULARY` (the synthesiser's action names plus "idle", so
`synth.ACTIONS` can score it) with side, direction, speed, turning and repetition attributes, and a
HumanML3D-style caption composing them ("A person walks forward slowly while turning left, then
waves with the right hand."). `caption_clips(clips)` gives one caption per clip.

It is a rule-based baseline in pure numpy, in the manner of the relational motion features of
Müller, Röder & Clausen (SIGGRAPH 2005: boolean tests such as "hand above the head", "foot raised",
thresholded per frame and read as runs), extended with a few continuous ones:

- per-frame features, vectorised over time, after a light low-pass of the joints (tracker jitter):
  hip-centre velocity over +-0.6 s in the heading frame of the hips (forward / backward /
  sideways), yaw rate, hip height below standing (standing height from the leg's bone lengths, so
  no pose has to be assumed), flight (both feet off the floor with the hips above standing), per-foot
  lift, speed and reach, torso pitch / roll / twist, head turn relative to the shoulders, and per
  arm the wrist relative to the shoulder in arm lengths (forward, outward, up), elbow bend, speed
  and local oscillation (std over 0.8 s); speeds are divided by sqrt(leg / 0.84 m) (Froude scaling)
  so one threshold fits every body size;
- two tracks labelled by ordered rules, each frame taken by the first rule that claims it: the body
  track (kneel, flight bouts -> hop / jumping jacks / skip / jumps, spins and turns, run / jog,
  lunge, squat or crouched walk, heels up -> tiptoe / calf raise, single-foot lifts -> kick / stomp
  / balance / march, other stepping -> walk / walk backwards / sidestep / step / walk in a circle,
  torso bends, twists, leans) and the arm track (throw, clap, crossed arms, hands on hips, stretch,
  punches, then per arm oscillating actions -- wave, conduct, arm circles, flapping, which need at
  least 1.5 crossings per second -- and held poses -- salute, raise up / forward / sideways, pointing
  when the head follows the arm, reaching when the torso leans into it -- then shrug and look
  around). Discrete events (flights, foot lifts, fast swings) are found as runs and padded to their
  wind-up and recovery. The arm track is read only while the body stands, walks or turns, and not
  within 0.6 s of a whole-body action, whose own arm motion starts before and ends after it;
- each track smoothed by a 0.5 s majority filter, runs shorter than `min_seconds` merged into a
  neighbour, and repetitions separated by pauses under `join_seconds` joined into one segment;
- where the body changes action every second or two among three or more kinds (a dance), the caption
  says less: that stretch is one "move_around" segment ("moves around, turning to the left"), and only
  held arm poses are named inside it (`_say_less`).

Departures from a learned captioner: the thresholds were set by hand on the synthesiser's motion
(seeds other than the scored one), so they suit clean, upright, mocap-like motion; actions that are
kinematically alike get the more generic label (pointing forward reads as raising an arm forward,
reaching up as raising an arm), and counts are given only for discrete repetitions (squats, jumps,
kicks, bows, lunges, stomps). `experiments/eval_captioner.py` scores it per action against the
synthesiser's labels (results/captioner.json).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxschur.human import synth
from jaxschur.human.skeleton import ANKLE_TO_SOLE, FPS, HumanClip, J

# Labels the captioner can emit; all but "idle" and "move_around" are synth.ACTIONS names ("raise_arm"
# with side "both" is the synthesiser's "raise_arms").
VOCABULARY: tuple[str, ...] = (
    "idle",
    "walk",
    "jog",
    "run",
    "walk_backwards",
    "sidestep",
    "turn_in_place",
    "walk_circle",
    "march",
    "crouch_walk",
    "hop",
    "skip",
    "tiptoe",
    "step",
    "squat",
    "lunge",
    "jump_in_place",
    "jump_forward",
    "jumping_jacks",
    "bow",
    "kneel",
    "kick",
    "spin",
    "balance",
    "stretch",
    "twist",
    "toe_touch",
    "calf_raise",
    "lean",
    "stomp",
    "wave",
    "raise_arm",
    "clap",
    "punch",
    "point",
    "reach",
    "arm_circles",
    "shrug",
    "conduct",
    "throw",
    "cross_arms",
    "salute",
    "flap_arms",
    "hands_on_hips",
    "look_around",
    "move_around",  # not a synthesiser action: a busy stretch the rules do not name (see _say_less)
)
LOCOMOTION = (
    "walk",
    "jog",
    "run",
    "walk_backwards",
    "sidestep",
    "walk_circle",
    "march",
    "crouch_walk",
    "skip",
    "tiptoe",
    "step",
    "hop",
)
# Body labels during which the arm track is read (the others move the arms themselves).
_ARMS_FREE = (
    "idle",
    "walk",
    "walk_backwards",
    "sidestep",
    "turn_in_place",
    "walk_circle",
    "step",
    "tiptoe",
    "crouch_walk",
)


@dataclasses.dataclass(frozen=True)
class CaptionSegment:
    """One detected action: frames [start, end)."""

    label: str  # one of VOCABULARY
    start: int
    end: int
    track: str = "body"  # "body" (locomotion / whole body) or "arms" (upper body)
    side: str = "none"  # left / right / both: the limb that acts (kick, wave, hop on, kneel on, ...)
    direction: str = "none"  # forward / backward / left / right / up / sideways / side / in place
    speed: str = ""  # "slow", "" (typical) or "fast" for locomotion
    turning: str = "none"  # left / right: the heading turns during a locomotion segment
    reps: int = 1
    value: float = 0.0  # turn angle (deg) of turns and spins, mean speed (m/s) of locomotion

    @property
    def synth_name(self) -> str:
        """The synthesiser's action name for this label."""
        return "raise_arms" if self.label == "raise_arm" and self.side == "both" else self.label


@dataclasses.dataclass(frozen=True)
class CaptionResult:
    caption: str
    segments: tuple[CaptionSegment, ...]
    fps: float = FPS


@dataclasses.dataclass(frozen=True)
class CaptionerConfig:
    denoise_seconds: float = 0.1  # joints low-passed (two passes of a box this long) before the features
    smooth_seconds: float = 0.5  # majority filter window
    min_seconds: float = 0.4  # shorter runs are merged into a neighbour
    join_seconds: float = 1.0  # a pause shorter than this between two runs of one action joins them
    # "say less": a run of body segments each shorter than busy_seconds holding at least busy_segments
    # actions of three or more kinds (dancing, free movement: what the rules were not written for) is
    # read as one "move_around" segment
    busy_segments: int = 5
    busy_seconds: float = 2.0


# ------------------------------------------------------------------------------------ helpers


def _box(x: np.ndarray, n: int) -> np.ndarray:
    """Centred moving average along axis 0 over n frames (edge-padded). x: (T, ...)."""
    n = max(1, int(n))
    x = np.asarray(x, float)
    if n == 1 or len(x) == 0:
        return x
    a, b = (n - 1) // 2, n // 2
    xp = np.concatenate([np.repeat(x[:1], a, 0), x, np.repeat(x[-1:], b, 0)], 0)
    c = np.cumsum(np.concatenate([np.zeros((1,) + x.shape[1:]), xp], 0), 0)
    return (c[n:] - c[:-n]) / n


def _roll(x: np.ndarray, n: int, fn) -> np.ndarray:
    """Centred rolling reduction (np.max, np.min, ...) over n frames along axis 0 (edge-padded)."""
    n = max(1, int(n))
    x = np.asarray(x)
    a, b = (n - 1) // 2, n // 2
    xp = np.concatenate([np.repeat(x[:1], a, 0), x, np.repeat(x[-1:], b, 0)], 0)
    return fn(np.lib.stride_tricks.sliding_window_view(xp, n, axis=0), axis=-1)


def _std(x: np.ndarray, n: int) -> np.ndarray:
    """Centred rolling standard deviation along axis 0."""
    m = _box(x, n)
    return np.sqrt(np.maximum(_box(x * x, n) - m * m, 0.0))


def _dilate(mask: np.ndarray, before: int, after: int) -> np.ndarray:
    """True within `before` frames before and `after` frames after any True frame. mask: (T,)."""
    T = len(mask)
    out = np.zeros(T, bool)
    for a, b in _runs(mask):
        out[max(0, a - before) : min(T, b + after)] = True
    return out


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) of each run of True."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    d = np.flatnonzero(np.diff(m.astype(np.int8)))
    return list(zip(d[::2].tolist(), d[1::2].tolist()))


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


# ----------------------------------------------------------------------------------- features


def features(joints: np.ndarray, fps: float = FPS) -> dict[str, np.ndarray]:
    """Per-frame kinematic features of one clip. joints: (T, 22, 3) metres, z up.

    Lengths are in metres except where named relative: `drop` in leg lengths, the `w_*` wrist
    coordinates in arm lengths. Pairs are (T, 2) ordered [left, right].
    """
    P = np.asarray(joints, float)
    assert P.ndim == 3 and P.shape[1:] == (22, 3), P.shape
    T = P.shape[0]
    hw = max(3, int(round(0.5 * fps)))
    # body heading from the hip line (the pelvis does not bend with the spine)
    lat = P[:, J["l_hip"], :2] - P[:, J["r_hip"], :2]  # (T, 2) towards the body's left
    lat = _box(lat / np.maximum(np.linalg.norm(lat, axis=1, keepdims=True), 1e-9), hw)
    lat /= np.maximum(np.linalg.norm(lat, axis=1, keepdims=True), 1e-9)
    fwd = np.stack([lat[:, 1], -lat[:, 0]], 1)  # (T, 2)
    heading = np.unwrap(np.arctan2(fwd[:, 1], fwd[:, 0]))
    yaw_rate = _box(np.gradient(heading) * fps if T > 1 else np.zeros(T), hw)
    hipc = 0.5 * (P[:, J["l_hip"]] + P[:, J["r_hip"]])  # (T, 3)
    # displacement over +-0.6 s in the body frame at t: locomotion velocity without the gait's sway
    h = max(1, int(round(0.6 * fps)))
    idx = np.arange(T)
    dxy = hipc[np.minimum(idx + h, T - 1), :2] - hipc[np.maximum(idx - h, 0), :2]  # (T, 2)
    span = (np.minimum(idx + h, T - 1) - np.maximum(idx - h, 0)) / fps
    vel = dxy / np.maximum(span, 1e-9)[:, None]
    vf = np.sum(vel * fwd, 1)
    vl = np.sum(vel * lat, 1)

    def seg(a, b):
        return float(np.median(np.linalg.norm(P[:, J[a]] - P[:, J[b]], axis=-1)))

    leg = 0.5 * sum(seg(f"{s}_hip", f"{s}_knee") + seg(f"{s}_knee", f"{s}_ankle") for s in "lr")
    arm = 0.5 * sum(seg(f"{s}_shoulder", f"{s}_elbow") + seg(f"{s}_elbow", f"{s}_wrist") for s in "lr")
    ank = P[:, [J["l_ankle"], J["r_ankle"]]]  # (T, 2, 3)
    toe = P[:, [J["l_foot"], J["r_foot"]]]
    floor = float(np.percentile(np.minimum(ank[:, 0, 2], ank[:, 1, 2]), 2)) - ANKLE_TO_SOLE
    toe_floor = float(np.percentile(np.minimum(toe[:, 0, 2], toe[:, 1, 2]), 2))
    stand = floor + ANKLE_TO_SOLE + 0.99 * leg
    drop = (stand - hipc[:, 2]) / leg  # (T,) > 0 lowered, < 0 raised
    ank_h = ank[:, :, 2] - floor - ANKLE_TO_SOLE  # (T, 2)
    toe_h = toe[:, :, 2] - toe_floor
    rel = ank[:, :, :2] - hipc[:, None, :2]  # feet relative to the hip centre, body frame
    foot_fwd = np.sum(rel * fwd[:, None], -1)  # (T, 2)
    foot_lat = np.sum(rel * lat[:, None], -1)
    toe_v = np.linalg.norm(np.gradient(toe, axis=0), axis=-1) * fps if T > 1 else np.zeros((T, 2))
    knee_h = P[:, [J["l_knee"], J["r_knee"]], 2] - floor  # (T, 2)
    # torso: neck over pelvis
    up = P[:, J["neck"]] - P[:, J["pelvis"]]
    pitch = np.arctan2(np.sum(up[:, :2] * fwd, 1), up[:, 2])
    roll = np.arctan2(np.sum(up[:, :2] * lat, 1), up[:, 2])
    sh = P[:, J["l_shoulder"], :2] - P[:, J["r_shoulder"], :2]
    twist = _wrap(np.arctan2(sh[:, 1], sh[:, 0]) - np.arctan2(lat[:, 1], lat[:, 0]))
    # shoulder frame: lateral along the shoulder line, forward horizontal, z up
    sl = sh / np.maximum(np.linalg.norm(sh, axis=1, keepdims=True), 1e-9)
    sf = np.stack([sl[:, 1], -sl[:, 0]], 1)
    hd = P[:, J["head"]] - P[:, J["neck"]]
    hn = np.maximum(np.linalg.norm(hd, axis=1), 1e-9)
    s3d = P[:, J["l_shoulder"]] - P[:, J["r_shoulder"]]
    s3d /= np.maximum(np.linalg.norm(s3d, axis=1, keepdims=True), 1e-9)
    # the head joint sits ~10 cm from the neck, so its direction is noisy: averaged over 0.5 s
    head_lat = _box(np.sum(hd * s3d, 1) / hn, hw)  # > 0: head turned / tilted left
    head_fwd = _box(np.sum(hd[:, :2] * sf, 1) / hn, hw)
    wr = P[:, [J["l_wrist"], J["r_wrist"]]]  # (T, 2, 3)
    so = P[:, [J["l_shoulder"], J["r_shoulder"]]]
    el = P[:, [J["l_elbow"], J["r_elbow"]]]
    d = wr - so
    sign = np.array([1.0, -1.0])
    w_fwd = np.sum(d[:, :, :2] * sf[:, None], -1) / arm  # (T, 2)
    w_out = np.sum(d[:, :, :2] * sl[:, None], -1) * sign / arm  # outward from the body
    w_up = d[:, :, 2] / arm
    ua, fa = el - so, wr - el
    cosang = np.sum(ua * fa, -1) / np.maximum(np.linalg.norm(ua, axis=-1) * np.linalg.norm(fa, axis=-1), 1e-9)
    elbow = np.arccos(np.clip(cosang, -1, 1))  # (T, 2) 0 = straight
    axis = up / np.maximum(np.linalg.norm(up, axis=1, keepdims=True), 1e-9)  # torso axis, pelvis to neck
    dn = np.linalg.norm(d, axis=-1)
    arm_flex = np.arccos(np.clip(-np.sum(d * axis[:, None], -1) / np.maximum(dn, 1e-9), -1, 1))  # (T, 2)
    w_rel_v = np.linalg.norm(np.gradient(d, axis=0), axis=-1) * fps / arm if T > 1 else np.zeros((T, 2))
    w_v = np.linalg.norm(np.gradient(wr, axis=0), axis=-1) * fps if T > 1 else np.zeros((T, 2))
    w_dist = np.linalg.norm(wr[:, 0] - wr[:, 1], axis=-1) / arm
    w_head = np.linalg.norm(wr - P[:, None, J["head"]], axis=-1) / arm  # (T, 2)
    n8 = int(round(0.8 * fps))
    w_osc = np.sqrt(sum(_std(c, n8) ** 2 for c in (w_fwd, w_out, w_up)))  # (T, 2) local wrist motion
    # shoulder elevation along the torso axis (shrug), relative to the clip's lowest
    s3 = P[:, J["spine3"]]
    ax = P[:, J["neck"]] - s3
    ax /= np.maximum(np.linalg.norm(ax, axis=1, keepdims=True), 1e-9)
    shz = _box(np.sum((so - s3[:, None]) * ax[:, None], -1).mean(1), int(round(0.3 * fps)))
    shrug = (shz - np.percentile(shz, 10)) / arm
    return dict(
        fps=np.array(fps),
        leg=np.array(leg),
        arm=np.array(arm),
        heading=heading,
        yaw_rate=yaw_rate,
        vf=vf,
        vl=vl,
        hip_xy=hipc[:, :2],
        drop=drop,
        ank_h=ank_h,
        toe_h=toe_h,
        foot_fwd=foot_fwd,
        foot_lat=foot_lat,
        toe_v=toe_v,
        knee_h=knee_h,
        pitch=pitch,
        roll=roll,
        twist=twist,
        head_lat=head_lat,
        head_fwd=head_fwd,
        w_fwd=w_fwd,
        w_out=w_out,
        w_up=w_up,
        elbow=elbow,
        arm_flex=arm_flex,
        w_rel_v=w_rel_v,
        w_v=w_v,
        w_dist=w_dist,
        w_head=w_head,
        w_osc=w_osc,
        shrug=shrug,
    )


# ------------------------------------------------------------------------------- body labels

_SIDES = ("left", "right")


def _froude(F) -> float:
    """Speeds scale with sqrt(leg length); divide by this to compare bodies of any size."""
    return float(np.sqrt(F["leg"] / 0.84))


def _crossings(x: np.ndarray, thr: float) -> int:
    """Sign changes of x, counting only excursions beyond +-thr (hysteresis)."""
    s = np.where(x > thr, 1, np.where(x < -thr, -1, 0))
    s = s[s != 0]
    return int(np.count_nonzero(np.diff(s))) if len(s) > 1 else 0


def _cycles(x: np.ndarray, n: int, thr: float) -> int:
    """Crossings of x about its local (n-frame) mean: two per oscillation."""
    return _crossings(x - _box(x, n), thr) if len(x) > 2 else 0


def _group(runs, gap: int) -> list[list[tuple[int, int]]]:
    """Runs split into bouts whose members are less than `gap` frames apart."""
    out: list[list[tuple[int, int]]] = []
    for r in runs:
        if out and r[0] - out[-1][-1][1] < gap:
            out[-1].append(r)
        else:
            out.append([r])
    return out


def _span(T, a, b) -> np.ndarray:
    m = np.zeros(T, bool)
    m[max(0, int(a)) : min(T, int(b))] = True
    return m


class _Track:
    """Per-frame label, side and direction strings, written once each by rules in priority order."""

    def __init__(self, T: int, free=None):
        self.lab = np.full(T, "idle", dtype=object)
        self.side = np.full(T, "none", dtype=object)
        self.dirn = np.full(T, "none", dtype=object)
        self.free = np.ones(T, bool) if free is None else np.asarray(free, bool).copy()
        self.T = T

    def put(self, mask, name, side="none", d="none"):
        m = mask & self.free
        self.lab[m], self.side[m], self.dirn[m] = name, side, d
        self.free[m] = False

    def put_span(self, a, b, name, side="none", d="none"):
        self.put(_span(self.T, a, b), name, side, d)


def _body_labels(F) -> _Track:
    """The lower-body / whole-body track."""
    fps = float(F["fps"])
    T = len(F["drop"])
    sec = lambda s: max(1, int(round(s * fps)))  # noqa: E731
    tr = _Track(T)
    leg = float(F["leg"])
    fr = _froude(F)
    toe_h, ank_h, drop = F["toe_h"], F["ank_h"], F["drop"]
    speed = np.hypot(F["vf"], F["vl"]) / fr
    yaw = F["yaw_rate"]
    stepping = _roll(F["toe_v"].max(1), sec(1.0), np.max) > 0.4
    moving = (speed > 0.17) & stepping
    # 1. kneeling: a knee near the floor
    kneel = _dilate(_roll(F["knee_h"].min(1) < 0.17 * leg, sec(0.3), np.min), sec(1.2), sec(1.4))
    for a, b in _runs(kneel):
        tr.put_span(a, b, "kneel", _SIDES[int(np.argmin(F["knee_h"][a:b].min(0)))])
    # 2. flight: both feet off the floor with the hips above standing height, grouped into bouts
    air = (toe_h.min(1) > 0.035) & (_roll(drop, sec(0.3), np.min) < -0.035)
    for bout in _group([r for r in _runs(air) if r[1] - r[0] >= 2], sec(0.8)):
        _flight_bout(F, tr, bout, sec)
    # 3. turning on the spot: a spin when fast
    for a, b in _runs((np.abs(yaw) > 0.45) & (speed < 0.3)):
        d = "left" if yaw[a:b].mean() > 0 else "right"
        tr.put_span(a, b, "spin" if np.abs(yaw[a:b]).max() > 2.6 else "turn_in_place", d=d)
    # 4. running and jogging (their heels rise and their knees lift high, so before the rules below)
    for a, b in _runs(moving & tr.free):
        if float(np.percentile(speed[a:b], 75)) > 1.3:
            _locomotion(F, tr, a, b, sec)
    # 5. lunge: the hips go down with the feet split front to back, and come back
    split = np.abs(F["foot_fwd"][:, 0] - F["foot_fwd"][:, 1]) > 0.45 * leg
    for a, b in _runs(_dilate(split & (drop > 0.2), sec(0.5), sec(0.5))):
        if np.linalg.norm(F["hip_xy"][b - 1] - F["hip_xy"][a]) < 0.35 * leg:
            tr.put_span(a, b, "lunge", _SIDES[int(np.argmax(F["foot_fwd"][a:b].max(0)))], "forward")
    # 6. hips well down: a squat in place, a crouched walk when stepping along
    for a, b in _runs(_dilate(drop > 0.15, sec(0.3), sec(0.3))):
        if moving[a:b].mean() > 0.3:
            vf, vl = float(np.median(F["vf"][a:b])), float(np.median(F["vl"][a:b]))
            d = ("left" if vl > 0 else "right") if abs(vl) > abs(vf) else ("forward" if vf >= 0 else "backward")
            tr.put_span(a, b, "crouch_walk", d=d)
        elif (toe_h[a:b].max(1) < 0.03).mean() > 0.5:
            tr.put_span(a, b, "squat")
    # 7. heels up for a while: walking on tiptoes, or calf raises in place
    heels = (_box(ank_h.min(1), sec(0.3)) > 0.025) & (_box(toe_h.min(1), sec(0.3)) < 0.01)
    for a, b in _runs(_dilate(heels, sec(0.2), sec(0.2))):
        if b - a < sec(0.6):
            continue
        if moving[a:b].mean() > 0.2 and float(np.median(speed[a:b])) < 1.1:
            tr.put_span(a, b, "tiptoe", d="forward")
        elif (toe_h[a:b].max(1) < 0.02).mean() > 0.6:
            tr.put_span(a, b, "calf_raise")
    # 8. one foot lifted while the other stands: kick, stomp, balance, march
    _foot_events(F, tr, speed, sec)
    # 9. locomotion: stepping with net displacement
    for a, b in _runs(moving & tr.free):
        _locomotion(F, tr, a, b, sec)
    # 10. torso bends: toe touch, bow, reaching down
    pitch, roll = F["pitch"], F["roll"]
    for a, b in _runs(_dilate(pitch > 0.3, sec(0.2), sec(0.2))):
        p = float(pitch[a:b].max())
        flex = F["arm_flex"][a:b].max(0)
        if F["w_v"][max(0, a - sec(0.6)) : b + sec(0.6)].max() > 5.5:  # a throw's follow-through, for the arm track
            continue
        if float(drop[a:b].max()) > 0.07 and p < 0.95 and flex.max() > 0.8:
            s = flex > 0.8
            tr.put_span(a, b, "reach", "both" if s.all() else _SIDES[int(np.argmax(flex))], "down")
        else:
            tr.put_span(a, b, "toe_touch" if p > 0.75 and flex.min() > 0.8 else "bow")
    # 11. torso twists (repeated, arms slow) and side leans (arms not overhead)
    for a, b in _runs(_dilate(np.abs(F["twist"]) > 0.3, sec(0.3), sec(0.3))):
        if _crossings(F["twist"][a:b], 0.25) >= 2 and F["w_v"][a:b].max() < 5.5:
            tr.put_span(a, b, "twist")
    lean = (np.abs(roll) > 0.15) & ~(F["w_up"] > 0.5).all(1)
    for a, b in _runs(_dilate(lean, sec(0.3), sec(0.3))):
        if (F["w_up"][a:b] > 0.5).all(1).mean() > 0.2:  # a side stretch, for the arm track
            continue
        r = roll[a:b]
        tr.put_span(a, b, "lean", d="left" if r[np.argmax(np.abs(r))] > 0 else "right")
    return tr


def _flight_bout(F, tr: _Track, bout, sec):
    """Hops, jumping jacks, skips, runs or single jumps from a bout of flight phases."""
    T = tr.T
    leg = float(F["leg"])
    toe_h = F["toe_h"]
    a, b = bout[0][0], bout[-1][1]
    a0, b0 = max(0, a - sec(0.6)), min(T, b + sec(0.7))
    v = float(np.mean(F["vf"][a:b])) / _froude(F)
    gaps = [toe_h[y:x].max(1).min() for (_, y), (x, _) in zip(bout, bout[1:]) if x > y]
    if gaps and min(gaps) > 0.06:  # one foot held up between the flights
        k = int(np.argmin(toe_h[a:b].mean(0)))
        tr.put_span(a - sec(0.5), b + sec(0.5), "hop", _SIDES[k], "forward" if v > 0.25 else "in place")
        return
    spread = np.abs(F["foot_lat"][a0:b0, 0] - F["foot_lat"][a0:b0, 1])
    if np.ptp(spread) > 0.12 * leg:
        tr.put_span(a0, b0, "jumping_jacks")
        return
    if len(bout) >= 2 and v > 1.9:
        tr.put_span(a - sec(0.3), b + sec(0.3), "run", d="forward")
        return
    if len(bout) >= 2 and v > 0.4:
        tr.put_span(a - sec(0.5), b + sec(0.5), "skip", d="forward")
        return
    for x, y in bout:
        pre, post = max(0, x - 2), min(T - 1, y + 2)
        h = F["heading"][x]
        dx = float(np.dot(F["hip_xy"][post] - F["hip_xy"][pre], [np.cos(h), np.sin(h)]))
        fwd = dx > 0.22 * leg
        tr.put_span(
            x - sec(0.6), y + sec(0.7), "jump_forward" if fwd else "jump_in_place", d="forward" if fwd else "none"
        )


def _foot_events(F, tr: _Track, speed, sec):
    """Kicks, stomps, balances and marching from runs of one foot lifted while the other stands."""
    leg = float(F["leg"])
    toe_h = F["toe_h"]
    fps = float(F["fps"])
    events = []  # (start, end, foot, peak height, forward reach, lateral reach)
    for k in (0, 1):
        for a, b in _runs(toe_h[:, k] > 0.06):
            if b - a < 3:
                continue
            a1 = max(0, a - 1)
            events.append(
                (
                    a,
                    b,
                    k,
                    float(toe_h[a:b, k].max()),
                    float(np.abs(F["foot_fwd"][a:b, k] - F["foot_fwd"][a1, k]).max()),
                    float(np.abs(F["foot_lat"][a:b, k] - F["foot_lat"][a1, k]).max()),
                )
            )
    events.sort()
    high = [e for e in events if e[3] > 0.15 * leg and e[1] - e[0] < sec(1.0)]
    for e in high:  # marching: high knee lifts alternating between the feet, in place or slowly forward
        v = float(speed[e[0] : e[1]].mean())
        if v < 1.0 and e[3] < 0.45 * leg and any(o[2] != e[2] and abs(o[0] - e[0]) < sec(1.3) for o in high):
            tr.put_span(e[0] - sec(0.4), e[1] + sec(0.4), "march", d="forward" if v > 0.2 else "in place")
    for a, b, k, peak, rf, rl in events:
        if toe_h[a:b, 1 - k].max() > 0.04 or speed[a:b].mean() > 0.3:
            continue
        if (b - a) / fps > 1.2:
            tr.put_span(a - sec(0.4), b + sec(0.4), "balance", _SIDES[1 - k], "forward" if rf < 0.15 * leg else "back")
        elif peak > 0.2 * leg and max(rf, rl) > 0.2 * leg:
            tr.put_span(a - sec(0.35), b + sec(0.35), "kick", _SIDES[k], "forward" if rf > rl else "side")
        elif peak > 0.1 * leg and max(rf, rl) < 0.15 * leg:
            tr.put_span(a - sec(0.3), b + sec(0.3), "stomp", _SIDES[k])


def _locomotion(F, tr: _Track, a, b, sec):
    """Label a run of stepping with net displacement by direction, speed, posture and turning."""
    fr = _froude(F)
    vf, vl = F["vf"][a:b] / fr, F["vl"][a:b] / fr
    dur = (b - a) / float(F["fps"])
    mf, ml = float(np.median(vf)), float(np.median(vl))
    pace = float(np.percentile(np.hypot(vf, vl), 75))  # the speed reached, past the start and stop
    swings = sum(len([r for r in _runs(F["toe_v"][a:b, k] > 0.3) if r[1] - r[0] >= 3]) for k in (0, 1))
    lateral = abs(ml) > abs(mf)
    if dur < 2.5 and swings <= 4:
        d = ("left" if ml > 0 else "right") if lateral else ("forward" if mf > 0 else "backward")
        tr.put_span(a, b, "step", d=d)
    elif lateral:
        tr.put_span(a, b, "sidestep", d="left" if ml > 0 else "right")
    elif mf < 0:
        tr.put_span(a, b, "walk_backwards", d="backward")
    elif pace > 2.58:
        tr.put_span(a, b, "run", d="forward")
    elif pace > 1.6:
        tr.put_span(a, b, "jog", d="forward")
    elif np.abs(F["yaw_rate"][a:b]).mean() > 0.35:
        tr.put_span(a, b, "walk_circle", d="left" if F["yaw_rate"][a:b].mean() > 0 else "right")
    else:
        tr.put_span(a, b, "walk", d="forward")


# -------------------------------------------------------------------------------- arm labels


def _arm_labels(F, body: _Track) -> _Track:
    """The upper-body track, read where the body stands, walks or turns (and not next to a whole-body
    action, whose arm motion starts before and ends after its own segment)."""
    fps = float(F["fps"])
    T = len(F["drop"])
    sec = lambda s: max(1, int(round(s * fps)))  # noqa: E731
    busy = _dilate(~np.isin(body.lab, _ARMS_FREE), sec(0.6), sec(0.6))
    tr = _Track(T, ~busy)
    up, fw, out, elb, osc = F["w_up"], F["w_fwd"], F["w_out"], F["elbow"], F["w_osc"]
    pitch, roll = F["pitch"], F["roll"]
    n = sec(0.8)
    # throw: one fast swing of a hand that was overhead, the torso turning into it
    for k in (0, 1):
        for a, b in _runs(_dilate(F["w_v"][:, k] > 5.5, sec(0.8), sec(0.8))):
            if up[a:b, k].max() > 0.4 and np.abs(F["twist"][a:b]).max() > 0.25:
                tr.put_span(a, b, "throw", _SIDES[k])
    # clap: the wrists meet in front, repeatedly
    near = (_roll(F["w_dist"], n, np.min) < 0.35) & (fw.min(1) > 0.5)
    for a, b in _runs(_dilate(near, sec(0.2), sec(0.2))):
        if _cycles(F["w_dist"][a:b], n, 0.05) >= 3:
            tr.put_span(a, b, "clap", "both")
    # crossed arms, hands on hips: both arms held still in a bent pose
    still2 = osc.max(1) < 0.06
    tr.put(_dilate((out < -0.3).all(1) & still2, sec(0.2), sec(0.2)), "cross_arms", "both")
    hips = (elb > 1.3).all(1) & (up < -0.5).all(1) & (up > -0.85).all(1) & (np.abs(fw) < 0.2).all(1)
    tr.put(_dilate(hips & still2, sec(0.2), sec(0.2)), "hands_on_hips", "both")
    # stretch: both arms overhead with the torso leaning back or to a side
    both_up = (up > 0.7).all(1)
    for a, b in _runs(_dilate(both_up & (np.abs(roll) > 0.15), sec(0.3), sec(0.3))):
        r = roll[a:b]
        tr.put_span(a, b, "stretch", "left" if r[np.argmax(np.abs(r))] > 0 else "right", "side")
    tr.put(_dilate(both_up & (pitch < -0.05), sec(0.3), sec(0.3)), "stretch", d="up")
    # punches: short straight-arm extensions forward out of a bent guard
    hits = np.zeros((T, 2), bool)
    for k in (0, 1):
        for a, b in _runs((fw[:, k] > 0.8) & (elb[:, k] < 0.5) & (np.abs(up[:, k]) < 0.4)):
            if b - a < sec(0.45) and elb[max(0, a - sec(0.4)) : a + 1, k].max() > 1.4:
                hits[a:b, k] = True
    guard = _dilate(hits.any(1), sec(0.5), sec(0.5)) | ((elb > 1.0).any(1) & (fw > 0.2).any(1))
    for a, b in _runs(guard):  # the punches with the guard held before, between and after them
        s = hits[a:b].any(0)
        if not s.any():
            continue
        tr.put_span(a, b, "punch", "both" if s.all() else _SIDES[int(np.argmax(s))])
    # per arm: oscillating actions, then still poses
    lab2 = np.full((T, 2), "", dtype=object)
    dir2 = np.full((T, 2), "none", dtype=object)
    active = (up > -0.6) | (fw > 0.55) | (out > 0.5)  # (T, 2) the arm is away from hanging or swinging
    active = _roll(active, sec(0.4), np.max)  # big flaps pass through hanging
    for k in (0, 1):
        for a, b in _runs(_dilate((osc[:, k] > 0.05) & active[:, k], sec(0.1), sec(0.1))):
            q = (b - a) // 4  # the middle half: the raise before and the lowering after are not the action
            mid = slice(a + q, b - q)
            c = max(_cycles(x[a:b, k], n, 0.03) for x in (up, fw, out, elb))
            rate = max(_cycles(x[mid, k], n, 0.03) for x in (up, fw, out, elb)) / max((b - a - 2 * q) / fps, 1e-9)
            if c < 3 or rate < 1.5:  # repeated, and faster than raising and lowering an arm
                continue
            mu, mf, me = (float(np.median(x[mid, k])) for x in (up, fw, elb))
            if float(np.percentile(out[mid, k], 75)) > 0.7:
                sv, sh = float(np.std(up[mid, k])), float(np.std(fw[mid, k]))
                lab2[a:b, k] = "flap_arms" if sh < 0.45 * sv else "arm_circles"
                dir2[a:b, k] = "none" if sh < 0.45 * sv else _circle_dir(up[a:b, k], fw[a:b, k])
            elif mu > 0.4 and me > 0.9:
                lab2[a:b, k] = "wave"
            elif mf > 0.35 and mu > -0.35 and me > 0.7:
                lab2[a:b, k] = "conduct"
    still = _box(F["w_rel_v"], sec(0.3)) < 0.6  # arm lengths per second, relative to the shoulder
    straight = elb < 0.6
    poses = (
        ("salute", (F["w_head"] < 0.4) & (elb > 1.2) & (up > 0.15)),  # the hand at the brow, above the shoulder
        ("up", (up > 0.6) & straight),
        ("forward", (fw > 0.7) & (np.abs(up) < 0.45) & straight),
        ("sideways", (out > 0.7) & (np.abs(up) < 0.45) & straight),
    )
    for name, m in poses:
        m = m & still & (lab2 == "")
        lab2[m] = "salute" if name == "salute" else "raise_arm"
        dir2[m & (lab2 == "raise_arm")] = name
    _combine_arms(F, tr, lab2, dir2, sec)
    # shoulders and head
    tr.put(_dilate(_roll(F["shrug"] > 0.04, sec(0.25), np.min), sec(0.3), sec(0.3)), "shrug", "both")
    hl = F["head_lat"]
    turned = _roll(np.abs(hl) > 0.05, sec(0.3), np.min)  # held for 0.3 s
    for a, b in _runs(_dilate(turned, sec(0.6), sec(0.6))):
        x = hl[a:b]
        held = turned[a:b]
        if (x[held] > 0).any() and (x[held] < 0).any() and np.abs(roll[a:b]).max() < 0.1:
            first = x[np.flatnonzero(held)[0]]
            tr.put_span(a, b, "look_around", d="left" if first > 0 else "right")
    return tr


def _combine_arms(F, tr: _Track, lab2, dir2, sec):
    """Per-arm labels (T, 2) -> runs of one label on the left, the right or both arms."""
    L, R = lab2[:, 0], lab2[:, 1]
    name = np.where(L != "", L, R)
    side = np.where((L != "") & (R == L), "both", np.where(L != "", "left", np.where(R != "", "right", "none")))
    d = np.where(L != "", dir2[:, 0], dir2[:, 1])
    key = np.array([f"{a}|{b}|{c}" for a, b, c in zip(name, side, d)], dtype=object)
    key = _smooth(key, sec(0.3))
    for k, a, b in _merge_short(key, sec(0.3)):
        nm, sd, dd = k.split("|")
        if not nm:
            continue
        hl = F["head_lat"][a:b]
        if nm == "raise_arm" and sd != "both":  # pointing: the head turns to the arm, or tilts up with it
            toward = hl * (1.0 if sd == "left" else -1.0)
            if dd == "sideways" and float(np.median(toward)) > 0.035:
                nm, dd = "point", "side"
            elif dd == "up" and float(F["head_fwd"][a:b].min()) < -0.05:
                nm = "point"
        if nm == "raise_arm" and dd == "forward" and float(np.median(F["pitch"][a:b])) > 0.1:
            nm = "reach"  # the torso leans into it
        tr.put_span(a, b, nm, sd, dd)


def _circle_dir(up: np.ndarray, fw: np.ndarray) -> str:
    """Forward circles: the wrist moves forward at the top of the circle."""
    dfw = np.gradient(fw) if len(fw) > 1 else np.zeros_like(fw)
    top = up > np.median(up)
    return "forward" if float(np.mean(dfw[top])) > 0 else "backward"


# ------------------------------------------------------------------------------ segmentation


def _smooth(keys: np.ndarray, n: int) -> np.ndarray:
    """Majority filter over n frames. keys: (T,) hashable labels."""
    uniq, inv = np.unique(keys.astype(str), return_inverse=True)
    if len(uniq) == 1 or n <= 1:
        return keys
    onehot = np.eye(len(uniq))[inv]  # (T, U)
    votes = _box(onehot, n)
    votes[np.arange(len(keys)), inv] += 1e-6  # ties keep the frame's own label
    return uniq[np.argmax(votes, 1)].astype(object)


def _merge_short(keys: np.ndarray, min_len: int) -> list[list]:
    """Runs [key, start, end] with runs shorter than min_len absorbed by their longer neighbour."""
    runs: list[list] = []
    for i, k in enumerate(keys):
        if runs and runs[-1][0] == k:
            runs[-1][2] = i + 1
        else:
            runs.append([k, i, i + 1])
    while len(runs) > 1:
        lens = [r[2] - r[1] for r in runs]
        i = int(np.argmin(lens))
        if lens[i] >= min_len:
            break
        left = runs[i - 1] if i > 0 else None
        right = runs[i + 1] if i + 1 < len(runs) else None
        if right is None or (left is not None and (left[2] - left[1]) >= (right[2] - right[1])):
            left[2] = runs[i][2]
        else:
            right[1] = runs[i][1]
        del runs[i]
        j = 0
        while j + 1 < len(runs):  # join neighbours that now carry the same key
            if runs[j][0] == runs[j + 1][0]:
                runs[j][2] = runs[j + 1][2]
                del runs[j + 1]
            else:
                j += 1
    return runs


def _track_segments(F, lab, side, dirn, track, cfg: CaptionerConfig) -> list[CaptionSegment]:
    fps = float(F["fps"])
    keys = np.array([f"{a}|{b}|{c}" for a, b, c in zip(lab, side, dirn)], dtype=object)
    keys = _smooth(keys, int(round(cfg.smooth_seconds * fps)))
    runs = _merge_short(keys, max(1, int(round(cfg.min_seconds * fps))))
    gap = int(round(cfg.join_seconds * fps))
    i = 1
    while i + 1 < len(runs):  # repetitions with a short rest between them are one segment
        if runs[i][0].startswith("idle|") and runs[i][2] - runs[i][1] < gap and runs[i - 1][0] == runs[i + 1][0]:
            runs[i - 1][2] = runs[i + 1][2]
            del runs[i : i + 2]
        else:
            i += 1
    out = []
    for key, a, b in runs:
        name, s, d = key.split("|")
        out.append(_attributes(F, CaptionSegment(label=name, start=a, end=b, track=track, side=s, direction=d)))
    return out


# arm labels still said within a busy stretch: poses that hold still while the body moves
_HELD_ARMS = ("raise_arm", "stretch")


def _say_less(F, body: list, arms: list, cfg: CaptionerConfig) -> list[CaptionSegment]:
    """A run of consecutive body segments each shorter than cfg.busy_seconds, with at least
    cfg.busy_segments actions of three or more kinds among them, becomes one "move_around" segment
    (its net turn in `value`, its side in `direction`), and the arm segments mostly inside it are kept
    only if they are held poses: rules written for one action at a time name the pieces of a dance
    wrongly more often than rightly, so the caption says less."""
    fps = float(F["fps"])
    short = [s.end - s.start < cfg.busy_seconds * fps for s in body]
    out, busy, i = [], [], 0
    while i < len(body):
        j = i
        while j < len(body) and short[j]:
            j += 1
        acts = [s.label for s in body[i:j] if s.label != "idle"]
        if len(acts) >= cfg.busy_segments and len(set(acts)) >= 3:  # not one action's repetitions
            a, b = body[i].start, body[j - 1].end
            turn = float(np.degrees(F["heading"][b - 1] - F["heading"][a]))
            side = "left" if turn > 0 else "right"
            busy.append(CaptionSegment("move_around", a, b, "body", direction=side, value=abs(turn)))
            out.append(busy[-1])
            i = j
        else:
            out.extend(body[i : max(j, i + 1)])
            i = max(j, i + 1)
    for s in arms:
        inside = sum(_overlap(s, m) for m in busy)
        if inside <= 0.5 * (s.end - s.start) or s.label in _HELD_ARMS:
            out.append(s)
    return out


def _attributes(F, seg: CaptionSegment) -> CaptionSegment:
    """Speed class, turning and repetitions of a segment."""
    a, b = seg.start, seg.end
    kw = {}
    if seg.label in LOCOMOTION and seg.label not in ("hop", "step"):
        v = float(np.median(np.hypot(F["vf"][a:b], F["vl"][a:b])))
        nominal = {
            "walk": 1.15,
            "jog": 2.1,
            "run": 3.1,
            "walk_backwards": 0.65,
            "sidestep": 0.33,
            "walk_circle": 0.95,
            "march": 0.55,
            "crouch_walk": 0.6,
            "skip": 1.3,
            "tiptoe": 0.55,
        }
        r = v / _froude(F) / nominal.get(seg.label, 1.0)
        kw["speed"] = "slow" if r < 0.85 else ("fast" if r > 1.2 else "")
        kw["value"] = round(v, 2)
        turn = float(F["heading"][b - 1] - F["heading"][a])
        if seg.label != "walk_circle" and abs(turn) > np.radians(45):
            kw["turning"] = "left" if turn > 0 else "right"
    if seg.label in ("turn_in_place", "spin"):
        deg = abs(float(F["heading"][b - 1] - F["heading"][a])) * 180 / np.pi
        kw["value"] = round(deg)
        if seg.label == "spin":
            kw["reps"] = max(1, int(round(deg / 360)))
    count = {
        "squat": lambda: F["drop"][a:b] > 0.15,
        "jump_in_place": lambda: F["drop"][a:b] < -0.05,
        "jump_forward": lambda: F["drop"][a:b] < -0.05,
        "bow": lambda: F["pitch"][a:b] > 0.3,
        "toe_touch": lambda: F["pitch"][a:b] > 0.75,
        "lunge": lambda: F["drop"][a:b] > 0.2,
        "kick": lambda: F["toe_h"][a:b, 0 if seg.side == "left" else 1] > 0.15,
        "stomp": lambda: F["toe_h"][a:b, 0 if seg.side == "left" else 1] > 0.06,
    }.get(seg.label)
    if count is not None:
        kw["reps"] = max(1, len([r for r in _runs(count()) if r[1] - r[0] >= 3]))
    return dataclasses.replace(seg, **kw)


# ------------------------------------------------------------------------------------ caption

_TIMES = {1: "", 2: " twice", 3: " three times", 4: " four times", 5: " five times"}


def _hand(side: str, noun: str = "hand") -> str:
    return f"both {noun}s" if side == "both" else f"the {side} {noun}"


def phrase(seg: CaptionSegment) -> str:
    """Verb phrase (third person) for one segment."""
    adv = {"slow": " slowly", "fast": " quickly"}.get(seg.speed, "")
    turning = f" while turning {seg.turning}" if seg.turning in _SIDES else ""
    times = _TIMES.get(seg.reps, f" {seg.reps} times")
    s, d = seg.side, seg.direction
    P = {
        "idle": "stands still",
        "walk": f"walks forward{adv}{turning}",
        "jog": f"jogs forward{adv}{turning}",
        "run": f"runs forward{adv}{turning}",
        "walk_backwards": f"walks backwards{adv}{turning}",
        "sidestep": f"sidesteps to the {d}{adv}",
        "turn_in_place": f"turns {_turn_words(seg)}",
        "walk_circle": f"walks in a circle to the {d}{adv}",
        "march": "marches in place" if d == "in place" else f"marches forward{adv}",
        "crouch_walk": {"forward": "walks forward", "backward": "walks backwards"}.get(d, f"walks sideways to the {d}")
        + f" in a crouch{adv}",
        "skip": f"skips forward{adv}",
        "tiptoe": f"walks forward on tiptoes{adv}",
        "hop": f"hops {'forward ' if d == 'forward' else ''}on the {s} leg",
        "step": _step_words(d),
        "squat": f"squats{times}",
        "lunge": f"lunges forward with the {s} leg{times}",
        "jump_in_place": f"jumps in place{times}",
        "jump_forward": f"jumps forward{times}",
        "jumping_jacks": "does jumping jacks",
        "bow": f"bows{times}",
        "kneel": f"kneels on the {s} knee",
        "kick": f"kicks {'to the side' if d == 'side' else 'forward'} with the {s} leg{times}",
        "spin": f"spins around to the {d}",
        "balance": f"balances on the {s} leg",
        "stretch": f"stretches to the {s} with arms raised" if d == "side" else "stretches both arms overhead",
        "twist": "twists the torso from side to side",
        "toe_touch": f"bends down and touches the toes{times}",
        "calf_raise": "rises up on the toes",
        "lean": f"leans to the {d}",
        "stomp": f"stomps the {s} foot{times}",
        "wave": f"waves with {_hand(s)}",
        "raise_arm": _raise_words(s, d),
        "clap": "claps the hands",
        "punch": f"punches with {_hand(s)}",
        "point": f"points {'up' if d == 'up' else 'to the ' + s} with {_hand(s)}",
        "reach": f"reaches {d} with {_hand(s)}",
        "arm_circles": f"makes {d} circles with {_hand(s, 'arm')}",
        "shrug": "shrugs the shoulders",
        "conduct": f"conducts with {_hand(s)}",
        "throw": f"throws with {_hand(s)}",
        "cross_arms": "crosses the arms",
        "salute": f"salutes with {_hand(s)}",
        "flap_arms": "flaps the arms",
        "hands_on_hips": "puts the hands on the hips",
        "look_around": f"looks to the {d} and around",
        "move_around": "moves around" + (f", turning {_turn_words(seg)}" if seg.value > 90 else ""),
    }
    return P.get(seg.label, seg.label.replace("_", " "))


def _turn_words(seg: CaptionSegment) -> str:
    deg = seg.value
    if deg > 270:
        return f"all the way around to the {seg.direction}"
    if deg > 135:
        return f"around to the {seg.direction}"
    return f"to the {seg.direction}"


def _step_words(d: str) -> str:
    return {"forward": "steps forward", "backward": "steps backwards"}.get(d, f"steps to the {d}")


def _raise_words(s: str, d: str) -> str:
    where = {"up": "up", "forward": "in front", "sideways": "out to the side" + ("s" if s == "both" else "")}
    return f"raises {_hand(s, 'arm')} {where.get(d, 'up')}"


def compose(segments) -> str:
    """One sentence: body actions in order joined by "then"; arm actions during a locomotion
    segment become "while ..." clauses, otherwise they take their own place in the order."""
    body = [s for s in segments if s.track == "body" and s.label != "idle"]
    arms = [s for s in segments if s.track == "arms" and s.label != "idle"]
    items: list[tuple[int, str]] = []
    used = set()
    for b in body:
        text = phrase(b)
        if b.label in LOCOMOTION or b.label == "turn_in_place":
            during = [i for i, a in enumerate(arms) if _overlap(a, b) > 0.5 * (a.end - a.start)]
            if during:
                join = " and " if " while " in text else " while "
                text += join + " and ".join(_gerund(phrase(arms[i])) for i in during)
                used.update(during)
        items.append((b.start, text))
    items += [(a.start, phrase(a)) for i, a in enumerate(arms) if i not in used]
    items.sort(key=lambda x: x[0])
    texts = []
    for _, t in items:  # say a repeated phrase once
        if not texts or texts[-1] != t:
            texts.append(t)
    if not texts:
        return "A person stands still."
    return "A person " + ", then ".join(texts) + "."


def _overlap(a: CaptionSegment, b: CaptionSegment) -> int:
    return max(0, min(a.end, b.end) - max(a.start, b.start))


def _gerund(p: str) -> str:
    """'waves with the left hand' -> 'waving with the left hand'."""
    verb, _, rest = p.partition(" ")
    stem = verb[:-1] if verb.endswith("s") else verb
    irregular = {
        "puts": "putting",
        "runs": "running",
        "sidesteps": "sidestepping",
        "claps": "clapping",
        "stretches": "stretching",
        "crosses": "crossing",
        "touches": "touching",
        "reaches": "reaching",
        "punches": "punching",
        "does": "doing",
        "makes": "making",
        "rises": "rising",
        "waves": "waving",
        "raises": "raising",
        "salutes": "saluting",
        "lunges": "lunging",
        "shrugs": "shrugging",
        "flaps": "flapping",
        "skips": "skipping",
        "hops": "hopping",
    }
    g = irregular.get(verb, stem + "ing")
    return f"{g} {rest}".strip()


# ---------------------------------------------------------------------------------------- API


def describe(clip: HumanClip, cfg: CaptionerConfig | None = None) -> CaptionResult:
    """Segments (both tracks, in time order) and a caption for one clip."""
    cfg = cfg or CaptionerConfig()
    joints = np.asarray(clip.joints, float)
    assert joints.ndim == 3 and joints.shape[1:] == (22, 3), joints.shape
    if joints.shape[0] < 2:
        return CaptionResult("A person stands still.", (), clip.fps)
    n = int(round(cfg.denoise_seconds * clip.fps))
    if n > 1:
        joints = _box(_box(joints, n), n)  # (T, 22, 3) tracker jitter off; motions last longer than this
    F = features(joints, clip.fps)
    body = _body_labels(F)
    arms = _arm_labels(F, body)
    segs = _say_less(
        F,
        _track_segments(F, body.lab, body.side, body.dirn, "body", cfg),
        _track_segments(F, arms.lab, arms.side, arms.dirn, "arms", cfg),
        cfg,
    )
    segs.sort(key=lambda s: (s.start, s.track))
    return CaptionResult(compose(segs), tuple(segs), clip.fps)


def caption_clips(clips, cfg: CaptionerConfig | None = None) -> list[str]:
    """One caption per clip (for clips that come without any)."""
    return [describe(c, cfg).caption for c in clips]


# ------------------------------------------------------------------------------------ scoring

_LR_DIRECTIONS = ("sidestep", "turn_in_place", "walk_circle", "spin", "lean", "look_around")


def match(segments, truth, fps: float = FPS, min_overlap_seconds: float = 0.2, sides: bool = True) -> list[bool]:
    """For each true segment (objects with name, start, end, side, direction, as synth.Segment): is
    there a detected segment of the same (synth) name overlapping it by at least `min_overlap_seconds`
    (or half the true segment), with the same side where the action has one and the same left/right
    direction for turns, sidesteps, circles, spins, leans and head turns (unless `sides` is off)?"""
    need = max(1, int(round(min_overlap_seconds * fps)))
    out = []
    for g in truth:
        ok = False
        for s in segments:
            if s.synth_name != g.name:
                continue
            ov = min(s.end, g.end) - max(s.start, g.start)
            if ov < min(need, max(1, (g.end - g.start) // 2)):
                continue
            if sides and g.side != "none" and s.side != g.side:
                continue
            if sides and g.name in _LR_DIRECTIONS and s.direction != g.direction:
                continue
            ok = True
            break
        out.append(ok)
    return out


def evaluate(clips: int = 300, seed: int = 1, jitter_m: float = 0.0, cfg: CaptionerConfig | None = None) -> dict:
    """Caption `clips` feasible synthesiser clips and score them per action against their labels.

    `jitter_m` adds i.i.d. Gaussian noise of that many metres to every joint coordinate of every
    frame first (a tracker's jitter), from its own generator seeded by `seed`.
    """

    scfg = synth.SynthConfig(seed=seed, infeasible_share=0.0)
    rng = np.random.default_rng([seed, 1])
    hits: dict[str, list[bool]] = {n: [] for n in synth.ACTION_NAMES}
    label_hits: dict[str, list[bool]] = {n: [] for n in synth.ACTION_NAMES}
    n_pred = n_pred_ok = exact = order = 0
    seconds = 0.0
    for i in range(clips):
        clip, labels = synth.make_clip_with_labels(scfg, i)
        if jitter_m > 0:
            clip = dataclasses.replace(clip, joints=clip.joints + rng.normal(0.0, jitter_m, clip.joints.shape))
        res = describe(clip, cfg)
        seconds += clip.duration
        ok = match(res.segments, labels.segments, clip.fps)
        loose = match(res.segments, labels.segments, clip.fps, sides=False)
        for g, k, lk in zip(labels.segments, ok, loose):
            hits[g.name].append(k)
            label_hits[g.name].append(lk)
        exact += all(ok)
        found = [s for s in res.segments if s.label != "idle"]
        order += [s.synth_name for s in found] == [g.name for g in labels.segments]
        n_pred += len(found)
        n_pred_ok += sum(any(match([s], [g], clip.fps)[0] for g in labels.segments) for s in found)
    per_action = {n: round(float(np.mean(v)), 4) for n, v in hits.items() if v}
    supported = set(VOCABULARY) | {"raise_arms"}
    return {
        "clips": clips,
        "seed": seed,
        "jitter_m": jitter_m,
        "seconds": round(seconds, 1),
        "accuracy": round(float(np.mean(list(per_action.values()))), 4),
        "per_action": per_action,
        "per_action_label_only": {n: round(float(np.mean(v)), 4) for n, v in label_hits.items() if v},
        "segments_per_action": {n: len(v) for n, v in hits.items()},
        "unsupported": sorted(n for n in synth.ACTION_NAMES if n not in supported),
        "segment_accuracy": round(float(np.mean([x for v in hits.values() for x in v])), 4),
        "clip_all_found": round(exact / clips, 4),
        "clip_sequence_exact": round(order / clips, 4),
        "precision": round(n_pred_ok / max(n_pred, 1), 4),
        "detected_segments": n_pred,
        "true_segments": int(sum(len(v) for v in hits.values())),
    }


def main_action(res: CaptionResult) -> str:
    """The body label that covers the most frames of a described clip, idle left out ("idle" if none)."""
    frames: dict[str, int] = {}
    for s in res.segments:
        if s.track == "body" and s.label != "idle":
            frames[s.label] = frames.get(s.label, 0) + s.end - s.start
    return max(frames, key=lambda k: (frames[k], k)) if frames else "idle"


def score_labelled(items, cfg: CaptionerConfig | None = None) -> dict:
    """Score the captioner against hand labels. items: (clip, actions, allowed) per clip: `actions` the
    labels that name its main action (empty when no label of VOCABULARY does, e.g. dancing), `allowed`
    every label a caption may use for it without saying something wrong.

    main_accuracy: share of the clips with actions whose `main_action` is one of them; claim_precision:
    share of the detected segments (both tracks; neither "idle" nor "move_around", which claim nothing)
    whose label is allowed; per clip the caption, its main action, the labels it got wrong (`wrong`)
    and whether it said less (`said_less`: a "move_around" segment)."""
    rows = []
    for clip, actions, allowed in items:
        res = describe(clip, cfg)
        claims = [s.label for s in res.segments if s.label not in ("idle", "move_around")]
        main = main_action(res)
        rows.append(
            {
                "clip": clip.clip_id,
                "caption": res.caption,
                "main": main,
                "actions": list(actions),
                "main_ok": (main in actions) if actions else None,
                "claims": len(claims),
                "said_less": any(s.label == "move_around" for s in res.segments),
                "wrong": sorted({c for c in claims if c not in allowed}),
                "wrong_claims": sum(c not in allowed for c in claims),
            }
        )
    scored = [r["main_ok"] for r in rows if r["main_ok"] is not None]
    n_claims = sum(r["claims"] for r in rows)
    return {
        "clips": len(rows),
        "main_scored": len(scored),
        "main_accuracy": round(float(np.mean(scored)), 4) if scored else None,
        "claim_precision": round(1.0 - sum(r["wrong_claims"] for r in rows) / max(n_claims, 1), 4),
        "claims": n_claims,
        "per_clip": rows,
    }
