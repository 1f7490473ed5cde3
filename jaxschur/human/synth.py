"""Procedural human motion: parametric action primitives on a varied skeleton, with true captions.

Every clip is a `HumanClip` (22 SMPL / HumanML3D joints, metres, z up, x forward at rest) built from
1-4 actions out of `ACTIONS` (45 kinds: locomotion, whole body, arms), each with speed, amplitude,
direction, side and repetition parameters. The construction follows the classic kinematic
animation recipe (procedural locomotion as in Bruderlin & Calvert 1989, footstep-driven
placement, analytic two-bone leg IK):

- a body of sampled proportions (stature 1.5-1.95 m, limb ratios varied a few percent) whose bone
  lengths add up exactly to `skeleton.estimate_height`'s convention (`ANKLE_TO_SOLE`, `HEAD_TO_CROWN`);
- actions write additive curves into per-frame channels (root velocity and offsets, spine, neck,
  arm angles); consecutive actions overlap by `blend_seconds` and are cross-faded by smoothstep
  envelopes, so transitions are C1-smooth;
- the root path is the integral of the velocity channels; footsteps are planned on it (gaits place
  each landing under the future hip, whole-body actions script their own swings, pivots and jumps);
  a planted foot keeps its toe (and, when flat, its ankle) exactly still, so stance feet never slide;
- the root height is the standing height plus the action's offset plus the lowest foot's lift off
  its ground (jumps, hops and runs fly ballistically), lowered smoothly (softplus) where a leg
  could not reach its foot; two-bone IK then places the knees, so the feet touch the ground
  exactly when planted and never go below it. Upper body by forward kinematics with rotation
  matrices; every bone keeps its length to float precision.

A share of clips (`infeasible_share`, default 10%) carries a defect that video mocap produces and a
robot cannot or should not execute; they are tagged ("infeasible", kind) with kinds in
`INFEASIBLE_KINDS`, built to still pass `skeleton.check_clip` so curation can be scored on them.
Captions come from `captions.describe` with the actual parameters and never mention the tags.

How a person carries themselves is drawn per clip from a stream of its own (`_build`'s `style`) and
scaled by `SynthConfig.style`: the pelvis rests tilted forward or back (the lower spine bent the other
way, the chest level) and rolled a little to one side, takes a share of every trunk bend by tilting
about the hips, drops on the swing side and tilts a little in gait, and shifts the weight slowly from
leg to leg (rolling and moving over the loaded foot); the toes turn out and the stance is narrow to
wide. The ranges were set against the real-motion dev set's robot-side distributions
(`experiments.real_motion coverage`).
At style 0 the pelvis only yaws, so the pelvis-to-hip drop that `estimate_height` measures is vertical.

`make_clip_with_labels` returns per-action segments and per-foot contact flags for the captioner
and the tests. Everything is numpy, vectorised over frames; each clip depends on (seed, index) only.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable, Iterator

import numpy as np

from jaxschur.human import captions as _captions
from jaxschur.human.skeleton import (
    ANKLE_TO_SOLE,
    HEAD_TO_CROWN,
    NUM_JOINTS,
    SPINE_REST_DIRS,
    SPINE_REST_SHARE,
    HumanClip,
    J,
)

INFEASIBLE_KINDS = (
    "sit_on_air",
    "lie_on_air",
    "invisible_steps",
    "floating",
    "extreme_speed",
    "self_intersection",
    "jitter",
    "dropped_frames",
)
CATEGORIES = ("locomotion", "whole_body", "arms")
_MAX_SPEED = 13.5  # m/s: defects stay below skeleton.MAX_JOINT_SPEED (15) so check_clip passes them


@dataclasses.dataclass(frozen=True)
class SynthConfig:
    seed: int = 0
    infeasible_share: float = 0.1
    min_actions: int = 1
    max_actions: int = 4
    fps: float = 30.0
    min_seconds: float = 2.0  # per continuous action (walks, holds); repeated actions follow their count
    max_seconds: float = 6.0
    blend_seconds: float = 0.4  # overlap of consecutive actions
    height_range: tuple[float, float] = (1.5, 1.95)
    captions_per_clip: int = 3
    # how far people's carriage spreads (`_build`'s style: pelvic tilt, hip hinge and sway, a lean on
    # one leg and a slow weight shift, toe-out, stance width) as a share of the drawn ranges; 0: an
    # upright pelvis that only yaws, toes straight ahead, ankles 1.1 hip half-widths apart (the data
    # the shipped tracker was first trained on); 1: the spread measured against the real-motion dev set
    style: float = 0.0

    def __post_init__(self):
        if not 0.0 <= self.style <= 2.0:
            raise ValueError(f"style must be in [0, 2] (a share of the drawn ranges), got {self.style}")


@dataclasses.dataclass(frozen=True)
class Params:
    speed: float = 1.0  # tempo factor (1 = typical)
    amplitude: float = 1.0  # size factor (1 = typical)
    direction: str = "none"
    side: str = "none"
    reps: int = 1
    seconds: float = 3.0  # time at speed, or hold time, for continuous actions


@dataclasses.dataclass(frozen=True)
class ActionSpec:
    name: str
    category: str  # one of CATEGORIES
    render: Callable = dataclasses.field(repr=False, compare=False)
    directions: tuple[str, ...] = ("none",)
    sides: tuple[str, ...] = ("none",)
    reps: tuple[int, int] = (1, 1)
    speed: tuple[float, float] = (0.8, 1.3)
    amplitude: tuple[float, float] = (0.8, 1.2)
    side_only_for: tuple[str, ...] = ()  # directions for which the side matters (empty: all)


@dataclasses.dataclass(frozen=True)
class Segment:
    """One action of a clip: frames [start, end) (consecutive segments overlap by the blend)."""

    name: str
    category: str
    start: int
    end: int
    speed: float
    amplitude: float
    direction: str
    side: str
    reps: int
    seconds: float
    value: float = 0.0  # action-specific quantity: turn angle (deg), circle radius (m), stair count


@dataclasses.dataclass(frozen=True, eq=False)
class ClipLabels:
    clip_id: str
    segments: tuple[Segment, ...]
    height: float  # sampled stature, m (= skeleton.estimate_height of an upright clip)
    flat_contact: np.ndarray  # (T, 2) bool, [left, right]: foot flat on its ground, ankle and toe still
    toe_contact: np.ndarray  # (T, 2) bool: toe joint planted (flat or heel raised)
    defect: str = ""  # one of INFEASIBLE_KINDS, or "" for a clean clip
    time_scale: float = 1.0  # playback speed-up of an "extreme_speed" clip (1 otherwise)


# ----------------------------------------------------------------------------------------- body


@dataclasses.dataclass(frozen=True)
class Body:
    height: float
    thigh: float
    shin: float
    drop: float  # pelvis joint above the hip centre
    hip_w: float  # hip joint half-width
    spine: tuple[float, ...]  # pelvis-spine1, spine1-2, spine2-3, spine3-neck, neck-head lengths
    collar: tuple[float, float, float]  # spine3 -> left collar offset (x, y, z)
    shoulder: tuple[float, float, float]  # left collar -> left shoulder offset
    upper_arm: float
    forearm: float
    foot_f: float  # ankle -> toe joint, forward
    foot_d: float  # ankle -> toe joint, down
    hinge: float = 0.0  # share of a trunk bend the pelvis takes (tilting about the hips)
    toe_out: float = 0.0  # each foot's yaw outward of the heading when placed (rad)
    rest_tilt: float = 0.0  # the pelvis' forward tilt at rest, the lower spine bent back as much (rad)
    stance: float = 1.1  # ankle half-width in stance over the hip half-width
    sway: float = 0.0  # the pelvis' roll and tilt in gait, per unit of its yaw
    rest_roll: float = 0.0  # the pelvis' roll at rest (a habit of standing on one leg), the chest level (rad)

    @property
    def s(self) -> float:
        return self.height / 1.75

    @property
    def leg(self) -> float:
        return self.thigh + self.shin

    @property
    def toe_h(self) -> float:  # toe joint height with the foot flat on the ground
        return ANKLE_TO_SOLE - self.foot_d

    @property
    def z0(self) -> float:  # standing hip-centre height (knees 13 degrees short of straight)
        return ANKLE_TO_SOLE + 0.993 * self.leg

    @property
    def stance_w(self) -> float:  # ankle half-width in stance
        return self.stance * self.hip_w


_SPINE_DIRS = np.array(SPINE_REST_DIRS, float)
_SPINE_DIRS /= np.linalg.norm(_SPINE_DIRS, axis=1, keepdims=True)
_SPINE_SHARE = np.array(SPINE_REST_SHARE)
_ABD0 = 0.12  # rest abduction of the arms (rad)


def sample_body(rng: np.random.Generator, height_range=(1.5, 1.95)) -> Body:
    """A skeleton whose lengths sum to the sampled stature under estimate_height's convention."""
    H = float(rng.uniform(*height_range))
    r = np.clip(1.0 + 0.03 * rng.standard_normal(10), 0.92, 1.08)
    leg = 0.48 * H * r[0]
    thigh = leg * 0.5 * r[1] ** 0.5
    drop = 0.05 * H * r[2]
    spine_total = H - ANKLE_TO_SOLE - HEAD_TO_CROWN - leg - drop
    share = _SPINE_SHARE * r[3:8]
    spine = tuple(float(x) for x in spine_total * share / share.sum())
    return Body(
        height=H,
        thigh=thigh,
        shin=leg - thigh,
        drop=drop,
        hip_w=0.05 * H * r[8],
        spine=spine,
        collar=(0.0, 0.043 * H, 0.063 * H),
        shoulder=(0.0, 0.068 * H * r[9], -0.01 * H),
        upper_arm=0.172 * H * r[8] ** 0.5,
        forearm=0.146 * H * r[9] ** 0.5,
        foot_f=0.075 * H,
        foot_d=0.055 * H / 1.75,
    )


# ------------------------------------------------------------------------------------- channels

_CH = (
    "v_fwd",
    "v_lat",
    "yaw_rate",
    "off_fwd",
    "off_lat",
    "dz",
    "pelvis_yaw",
    "sp_pitch",
    "sp_roll",
    "sp_yaw",
    "nk_pitch",
    "nk_yaw",
    "nk_roll",
    "l_shrug",
    "l_flex",
    "l_azim",
    "l_twist",
    "l_elbow",
    "r_shrug",
    "r_flex",
    "r_azim",
    "r_twist",
    "r_elbow",
    "l_knee_out",
    "r_knee_out",
    "pelvis_pitch",
    "pelvis_roll",
)
_C = {n: i for i, n in enumerate(_CH)}
_ARM_KEYS = ("shrug", "flex", "azim", "twist", "elbow")
_ANGLE_CH = [_C[n] for n in _CH[7:23]]


def _ss(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _mj(x):  # minimum-jerk 0 -> 1
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (10.0 - 15.0 * x + 6.0 * x * x)


def _win(t, t0, t1, r):
    """0 before t0, smooth rise over r, 1, smooth fall over r ending at t1."""
    return _ss((t - t0) / r) * (1.0 - _ss((t - t1 + r) / r))


def _keys(t, ts, vs):
    """Smoothstep interpolation through keyframes (ts increasing); constant outside."""
    ts = np.asarray(ts, float)
    vs = np.asarray(vs, float)
    i = np.clip(np.searchsorted(ts, t, side="right") - 1, 0, len(ts) - 2)
    u = _ss((t - ts[i]) / np.maximum(ts[i + 1] - ts[i], 1e-9))
    return vs[i] + (vs[i + 1] - vs[i]) * u


def _cyc(t, t0, period, reps, ts, vs):
    """A keyframed cycle (fractions ts of one period, vs[0] == vs[-1]) repeated `reps` times from t0."""
    u = (t - t0) / period
    f = u - np.floor(u)
    inside = (u >= 0) & (u < reps)
    return np.where(inside, _keys(f, ts, vs), vs[0])


def _sides(side: str) -> tuple[str, ...]:
    return {"left": ("l",), "right": ("r",), "both": ("l", "r")}.get(side, ())


def _foot(side: str) -> int:
    return 0 if side == "left" else 1


def _sgn(side: str) -> float:
    return 1.0 if side == "left" else -1.0


class _K:
    """Frame-rate context: seconds -> frames, and the blend length B in frames."""

    def __init__(self, fps: float, blend: float):
        self.fps = fps
        self.B = max(2.0, round(blend * fps))

    def f(self, seconds: float) -> float:
        return seconds * self.fps


class _Part:
    """One rendered action: n frames of channel curves plus its foot program (local frame times)."""

    def __init__(self, name: str, p: Params, n: float, value: float = 0.0):
        self.name, self.p, self.value = name, p, value
        self.n = int(math.ceil(n))
        self.t = np.arange(self.n, dtype=float)
        self.ch: dict[str, np.ndarray] = {}
        self.gait: dict | None = None
        self.events: list[tuple] = []
        self.meta: dict = {}

    def add(self, key: str, v) -> None:
        v = np.broadcast_to(np.asarray(v, float), (self.n,))
        self.ch[key] = self.ch[key] + v if key in self.ch else v.copy()

    def arm(self, side: str, **curves) -> None:
        for s in _sides(side):
            for key, v in curves.items():
                self.add(f"{s}_{key}", v)

    def swing(self, foot: int, t0: float, t1: float, **kw) -> None:
        self.events.append((t0, 0, foot, t1, kw))

    def pivot(self, foot: int, t0: float, t1: float, pitch: float) -> None:
        self.events.append((t0, 1, foot, t1, {"pitch": pitch}))


# --------------------------------------------------------------------------------------- gaits


def _gait(
    name,
    b: Body,
    p: Params,
    k: _K,
    rng,
    *,
    run: float,
    stride: float,
    duty: float,
    lift: float,
    v: float = 0.0,
    lat: float = 0.0,
    turn: float = 0.0,
    heel: float = 0.0,
    alpha: float = 0.45,
    first: int | None = None,
    pattern: str = "alt",
    bump=(0.0, 0.0, 0.0),
    rise: float = 0.5,
    arms: float = 0.0,
    elbow: float = 0.25,
    pelvis: float = 0.0,
    lean: float = 0.0,
    dz: float = 0.0,
    lead: float = 0.0,
    tip: float = 0.0,
    width: float = 0.0,
    value: float = 0.0,
    **extra,
) -> _Part:
    """A stepping action: velocity/turn ramps, footstep rhythm, arm swing and pelvis rotation.

    `run` seconds at full speed (plus two 0.5 s ramps), `stride` seconds per full cycle of one foot,
    `duty` the stance fraction of a cycle, `lift` swing clearance (m), `heel` heel-off pitch (rad),
    `alpha` where in its stance a foot sits under the hip, `turn` total yaw change (rad).
    """
    fps, B = k.fps, k.B
    S = stride * fps
    r = 0.5 * fps
    lead_f = k.f(lead)
    t0 = B + lead_f
    tv = t0 + 2 * r + run * fps
    te = tv + 1.6 * S
    n = te + lead_f + B
    part = _Part(name, p, n, value)
    t = part.t
    act = _ss((t - t0) / r) - _ss((t - tv + r) / r)
    if v:
        part.add("v_fwd", v * act)
    if lat:
        part.add("v_lat", lat * act)
    if turn:
        part.add("yaw_rate", turn / ((tv - t0 - r) / fps) * act)
    if first is None:
        first = int(rng.integers(2))
    part.gait = dict(
        pattern=pattern,
        t0=t0,
        tv=tv,
        te=te,
        S=S,
        duty=duty,
        lift=lift,
        heel=heel,
        alpha=alpha,
        first=first,
        bump=bump,
        rise=rise,
        tip=tip,
        width=width,
        **extra,
    )
    if arms or pelvis:
        t_land_left = t0 + (1 - duty) * S + (0.0 if first == 0 else 0.5 * S)
        c = np.cos(2 * np.pi * (t - t_land_left) / S) * act
        part.add("l_flex", -arms * c)
        part.add("r_flex", arms * c)
        part.add("pelvis_yaw", -pelvis * c)
        part.add("sp_yaw", 0.7 * pelvis * c)
        # pelvic obliquity: the swing side drops, most at mid-stance of the other foot (left stance
        # mid-way: the right side lowest, a positive roll); and a small tilt twice a stride
        mid_left = 2 * np.pi * (t - t_land_left - 0.5 * duty * S) / S
        part.add("pelvis_roll", 1.5 * b.sway * pelvis * np.cos(mid_left) * act)
        part.add("pelvis_pitch", 0.3 * b.sway * pelvis * np.cos(2 * mid_left) * act)
    if elbow:
        part.arm("both", elbow=elbow)
    posture = _win(t, 0.0, part.n, B + lead_f) if lead_f else 1.0
    if lean:
        part.add("sp_pitch", lean * posture)
    if dz:
        part.add("dz", dz * posture)
    if tip:
        rise_tip = _ss((t - (t0 - k.f(0.42))) / k.f(0.4)) - _ss((t - te) / k.f(0.4))
        part.add("dz", _ankle_rise(b, tip * rise_tip))
    return part


def _ankle_rise(b: Body, pitch):
    """How much the ankle rises when the heel lifts by `pitch` about the toe joint."""
    return b.foot_f * np.sin(pitch) + b.foot_d * np.cos(pitch) - b.foot_d


def _walk(b, p, k, rng):
    return _gait(
        "walk",
        b,
        p,
        k,
        rng,
        v=1.15 * p.speed * b.s**0.5,
        run=p.seconds,
        stride=1.08 / p.speed**0.4,
        duty=0.6,
        lift=0.07 * b.s,
        heel=0.7,
        alpha=0.45,
        arms=0.3 * p.amplitude,
        elbow=0.3,
        pelvis=0.07 * p.amplitude,
        dz=-0.02 * b.s,
    )


def _jog(b, p, k, rng):
    return _gait(
        "jog",
        b,
        p,
        k,
        rng,
        v=2.1 * p.speed * b.s**0.5,
        run=p.seconds,
        stride=0.78 / p.speed**0.3,
        duty=0.42,
        lift=0.12 * b.s,
        heel=0.6,
        alpha=0.42,
        arms=0.4 * p.amplitude,
        elbow=1.3,
        pelvis=0.08,
        lean=0.08,
    )


def _run(b, p, k, rng):
    return _gait(
        "run",
        b,
        p,
        k,
        rng,
        v=3.1 * p.speed * b.s**0.5,
        run=p.seconds,
        stride=0.68 / p.speed**0.3,
        duty=0.33,
        lift=0.2 * b.s,
        heel=0.7,
        alpha=0.42,
        arms=0.55 * p.amplitude,
        elbow=1.5,
        pelvis=0.1,
        lean=0.15,
    )


def _walk_backwards(b, p, k, rng):
    return _gait(
        "walk_backwards",
        b,
        p,
        k,
        rng,
        v=-0.65 * p.speed * b.s**0.5,
        run=p.seconds,
        stride=1.05 / p.speed**0.3,
        duty=0.65,
        lift=0.06 * b.s,
        alpha=0.5,
        arms=0.15,
        elbow=0.3,
        lean=-0.03,
    )


def _sidestep(b, p, k, rng):
    sg = _sgn(p.direction)
    return _gait(
        "sidestep",
        b,
        p,
        k,
        rng,
        lat=sg * 0.35 * p.speed * b.s,
        run=p.seconds,
        stride=1.0 / p.speed**0.3,
        duty=0.7,
        lift=0.05 * b.s,
        alpha=0.5,
        first=_foot(p.direction),
        width=0.05 * b.s,
        elbow=0.2,
    )


def _turn_in_place(b, p, k, rng):
    deg = float(rng.choice([90, 180, 360]))
    ang = math.radians(deg)
    return _gait(
        "turn_in_place",
        b,
        p,
        k,
        rng,
        turn=_sgn(p.direction) * ang,
        run=max(0.1, ang / (1.3 * p.speed) - 0.5),
        stride=0.9,
        duty=0.65,
        lift=0.05 * b.s,
        alpha=0.5,
        first=_foot(p.direction),
        value=deg,
    )


def _walk_circle(b, p, k, rng):
    radius = 1.2 * p.amplitude * b.s
    v = 0.95 * p.speed * b.s**0.5
    run = 2 * np.pi * radius / v - 0.5
    return _gait(
        "walk_circle",
        b,
        p,
        k,
        rng,
        v=v,
        turn=_sgn(p.direction) * 2 * np.pi,
        run=run,
        stride=1.05 / p.speed**0.35,
        duty=0.62,
        lift=0.07 * b.s,
        heel=0.4,
        alpha=0.42,
        arms=0.25,
        elbow=0.3,
        pelvis=0.06,
        first=_foot(p.direction),
        value=radius,
    )


def _march(b, p, k, rng):
    v = 0.55 * p.speed * b.s**0.5 if p.direction == "forward" else 0.0
    return _gait(
        "march",
        b,
        p,
        k,
        rng,
        v=v,
        run=p.seconds,
        stride=1.1 / p.speed**0.3,
        duty=0.6,
        lift=0.04,
        bump=(0.12 * b.s, 0.0, 0.24 * b.s * p.amplitude),
        rise=0.4,
        alpha=0.5,
        arms=0.6 * p.amplitude,
        elbow=1.45,
    )


def _crouch_walk(b, p, k, rng):
    return _gait(
        "crouch_walk",
        b,
        p,
        k,
        rng,
        v=0.6 * p.speed * b.s**0.5,
        run=p.seconds,
        stride=1.2 / p.speed**0.3,
        duty=0.66,
        lift=0.06 * b.s,
        heel=0.2,
        alpha=0.45,
        arms=0.15,
        elbow=0.6,
        lean=0.35,
        dz=-0.27 * b.leg * p.amplitude,
        lead=0.5,
    )


def _skip(b, p, k, rng):
    return _gait(
        "skip",
        b,
        p,
        k,
        rng,
        v=1.3 * p.speed * b.s**0.5,
        run=p.seconds,
        stride=0.8 / p.speed**0.3,
        duty=0.55,
        lift=0.12 * b.s,
        heel=0.3,
        alpha=0.42,
        arms=0.6 * p.amplitude,
        elbow=1.1,
        pattern="skip",
        hop_lift=0.07 * b.s,
    )


def _tiptoe(b, p, k, rng):
    return _gait(
        "tiptoe",
        b,
        p,
        k,
        rng,
        v=0.55 * p.speed * b.s**0.5,
        run=p.seconds,
        stride=0.85 / p.speed**0.3,
        duty=0.62,
        lift=0.05 * b.s,
        alpha=0.45,
        arms=0.15,
        elbow=0.5,
        tip=0.55 * p.amplitude,
        lead=0.45,
    )


def _climb_stairs(b, p, k, rng):
    steps = p.reps
    tread, rise_h = 0.28 * b.s, float(rng.uniform(0.13, 0.19))
    S = 1.2 / p.speed**0.3
    v = tread / (0.5 * S)
    return _gait(
        "climb_stairs",
        b,
        p,
        k,
        rng,
        v=v,
        run=max(0.2, steps * tread / v - 0.5),
        stride=S,
        duty=0.65,
        lift=0.12,
        heel=0.2,
        alpha=0.4,
        arms=0.15,
        elbow=0.3,
        lean=0.1,
        pattern="climb",
        steps=steps,
        step_h=rise_h,
        value=steps,
    )


def _hop(b, p, k, rng):
    B = k.B
    h = _foot(p.side)
    sg = _sgn(p.side)
    Sh = k.f(0.55 / p.speed)
    flight = 0.42 * Sh
    t_up = B + k.f(0.3)
    t_first = t_up + k.f(0.3)
    hops = [(t_first + i * Sh, t_first + i * Sh + flight) for i in range(p.reps)]
    t_last = hops[-1][1]
    t_down = t_last + k.f(0.35)
    n = t_down + k.f(0.3) + B
    part = _Part("hop", p, n)
    t = part.t
    if p.direction == "forward":
        part.add("v_fwd", 0.5 * p.speed * b.s * _win(t, t_first - k.f(0.1), t_last, k.f(0.25)))
    part.add("off_lat", sg * 0.9 * b.stance_w * _win(t, 0.0, part.n, B + k.f(0.3)))
    part.arm("both", flex=0.5, azim=1.2, elbow=0.6)
    part.gait = dict(
        pattern="hop",
        hop=h,
        t_up=t_up,
        t_down=t_down,
        hops=hops,
        tv=t_last,
        duty=0.58,
        S=Sh,
        lift=0.1 * p.amplitude * b.s,
        alpha=0.45,
        hold_bump=(-0.1 * b.s, 0.0, 0.22 * b.s),
        hold_rise=k.f(0.3) / (t_down - t_up),
    )
    return part


def _step(b, p, k, rng):
    fps, B = k.fps, k.B
    d = 0.45 * b.leg * p.amplitude
    ux, uy = {"forward": (1.0, 0.0), "backward": (-1.0, 0.0), "left": (0.0, 1.0), "right": (0.0, -1.0)}[p.direction]
    if p.direction in ("left", "right"):
        lead = _foot(p.direction)
        d *= 0.6
    else:
        lead = int(rng.integers(2))
    P = k.f(0.9 / p.speed**0.5)
    n = B + p.reps * P + k.f(0.15) + B
    part = _Part("step", p, n)
    t = part.t
    x = np.zeros(part.n)
    for i in range(p.reps):
        ta = B + i * P
        m0, m1 = ta + 0.1 * P, ta + 0.85 * P
        x += d * _ss((t - m0) / (m1 - m0))
        part.swing(lead, ta, ta + 0.55 * P, ref=m1, lift=0.05 * b.s)
        part.swing(1 - lead, ta + 0.5 * P, ta + 0.95 * P, ref=m1, lift=0.05 * b.s)
    vel = np.gradient(x) * fps
    part.add("v_fwd", ux * vel)
    part.add("v_lat", uy * vel)
    return part


# --------------------------------------------------------------------------------- whole body


def _squat(b, p, k, rng):
    B = k.B
    P = k.f(2.0 / p.speed)
    t0 = B + k.f(0.1)
    part = _Part("squat", p, t0 + p.reps * P + k.f(0.1) + B)
    u = _cyc(part.t, t0, P, p.reps, [0, 0.4, 0.55, 1.0], [0, 1, 1, 0])
    depth = 0.3 * b.leg * p.amplitude
    part.add("dz", -depth * u)
    part.add("off_fwd", -0.35 * depth * u)
    part.add("sp_pitch", 0.6 * p.amplitude * u)
    part.arm("both", flex=1.4 * u, elbow=0.15 * u)
    part.add("l_knee_out", 0.25 * u)
    part.add("r_knee_out", 0.25 * u)
    return part


def _lunge(b, p, k, rng):
    B = k.B
    f, o = _foot(p.side), 1 - _foot(p.side)
    P = k.f(2.6 / p.speed)
    t0 = B + k.f(0.05)
    part = _Part("lunge", p, t0 + p.reps * P + k.f(0.05) + B)
    stride = 0.62 * b.leg * p.amplitude
    depth = 0.3 * b.leg
    u = _cyc(part.t, t0, P, p.reps, [0, 0.05, 0.45, 0.55, 0.9, 1.0], [0, 0, 1, 1, 0, 0])
    dn = _cyc(part.t, t0, P, p.reps, [0, 0.15, 0.45, 0.55, 0.8, 1.0], [0, 0, 1, 1, 0, 0])
    part.add("off_fwd", 0.5 * stride * u)
    part.add("dz", -depth * dn)
    part.add("sp_pitch", 0.05 * dn)
    for i in range(p.reps):
        ti = t0 + i * P
        part.swing(f, ti, ti + 0.2 * P, dx=stride, lift=0.06 * b.s)
        part.pivot(o, ti + 0.18 * P, ti + 0.45 * P, 0.7)
        part.pivot(o, ti + 0.55 * P, ti + 0.8 * P, 0.0)
        part.swing(f, ti + 0.8 * P, ti + P, lift=0.06 * b.s)
    return part


def _jump_curves(part, k, b, takes, h, tf, lean=0.0):
    """Crouch before each take-off and absorb after each landing; flight comes from the feet."""
    t = part.t
    g = 8.0 * h / tf**2  # flight parabola's deceleration
    vz = 0.5 * g * tf  # take-off vertical speed
    t_ext = k.f(0.22)
    c = min(0.5 * vz * t_ext / k.fps, 0.28 * b.leg)  # crouch depth whose extension ends at the take-off speed
    ta = k.f(0.6)
    c2 = min(vz * ta / k.fps / 6.75, 0.2 * b.leg)  # landing absorb that starts at the touch-down speed
    dz = np.zeros(part.n)
    pre = np.zeros(part.n)
    for take in takes:
        tb = take - t_ext
        td = tb - k.f(0.3)
        land = take + k.f(tf)
        u1 = np.clip((t - td) / (tb - td), 0, 1)
        u2 = np.clip((t - tb) / t_ext, 0, 1)
        u3 = np.clip((t - land) / ta, 0, 1)
        down = np.where(t < tb, -c * _ss(u1), -c * (1 - u2 * u2))
        dz += np.where((t >= td) & (t < take), down, 0.0)
        dz += np.where((t >= land) & (t < land + ta), -c2 * 6.75 * u3 * (1 - u3) ** 2, 0.0)
        pre += np.where((t >= td) & (t < take), _ss(u1) * (1 - u2), 0.0)
    part.add("dz", dz)
    if lean:
        part.add("sp_pitch", lean * pre)
    return pre


def _jump(name, b, p, k, rng, forward: bool):
    B = k.B
    h = (0.17 if not forward else 0.14) * p.amplitude * b.s
    tf = 2.0 * math.sqrt(2.0 * h / 9.81)
    P = k.f(0.55 + tf + 0.65) / p.speed**0.3
    t0 = B + k.f(0.55)
    takes = [t0 + i * P for i in range(p.reps)]
    n = takes[-1] + k.f(tf) + k.f(0.7) + B
    part = _Part(name, p, n)
    t = part.t
    d = 0.65 * p.amplitude * b.s if forward else 0.0
    x = np.zeros(part.n)
    pre = _jump_curves(part, k, b, takes, h, tf, lean=0.3 if forward else 0.15)
    flex = np.zeros(part.n)
    for take in takes:
        land = take + k.f(tf)
        for f in (0, 1):
            part.swing(f, take, land, ref=land, lift=h, para=1, pbump=0.35)
        x += d * _mj((t - take) / (land - take))
        swing_ts = [take - k.f(0.55), take - k.f(0.2), take + 0.3 * k.f(tf), land + k.f(0.5)]  # back, then up
        flex += _keys(t, swing_ts, [0, -0.7, 1.6 if forward else 2.2, 0])
    if forward:
        part.add("v_fwd", np.gradient(x) * k.fps)
    part.arm("both", flex=flex, elbow=0.3 + 0.3 * pre)
    return part


def _jump_in_place(b, p, k, rng):
    return _jump("jump_in_place", b, p, k, rng, forward=False)


def _jump_forward(b, p, k, rng):
    return _jump("jump_forward", b, p, k, rng, forward=True)


def _jumping_jacks(b, p, k, rng):
    B = k.B
    P = k.f(1.1 / p.speed)
    tf = k.f(0.24)
    t0 = B + k.f(0.1)
    part = _Part("jumping_jacks", p, t0 + p.reps * P + k.f(0.2) + B)
    spread = 0.2 * b.s * p.amplitude
    for i in range(p.reps):
        ti = t0 + i * P
        for f, sg in ((0, 1.0), (1, -1.0)):
            part.swing(f, ti, ti + tf, dy=sg * spread, lift=0.06 * b.s, para=1, pbump=0.3)
            part.swing(f, ti + 0.5 * P, ti + 0.5 * P + tf, lift=0.06 * b.s, para=1, pbump=0.3)
    q = tf / P
    u = _cyc(part.t, t0, P, p.reps, [0, q + 0.05, 0.5, 0.5 + q + 0.05, 1.0], [0, 1, 1, 0, 0])
    part.arm("both", flex=2.9 * u, azim=1.45, elbow=0.1)
    dip = _cyc(part.t, t0, P, p.reps, [0, q, q + 0.12, 0.5, 0.5 + q, 0.5 + q + 0.12, 1.0], [0, 0, 1, 0, 0, 1, 0])
    part.add("dz", -0.04 * b.s * dip)
    return part


def _bow(b, p, k, rng):
    B = k.B
    P = k.f(3.0 / p.speed)
    t0 = B
    part = _Part("bow", p, t0 + p.reps * P + B)
    u = _cyc(part.t, t0, P, p.reps, [0, 0.3, 0.65, 1.0], [0, 1, 1, 0])
    depth = 0.75 * p.amplitude
    part.add("sp_pitch", depth * u)
    part.add("off_fwd", -0.08 * depth * u * b.s)
    part.add("nk_pitch", 0.2 * u)
    return part


def _kneel(b, p, k, rng):
    B = k.B
    f = _foot(p.side)
    knee_r = 0.06 * b.s
    theta = 1.2  # toes tucked under
    z_h = knee_r + b.thigh * 0.995
    a_z = b.toe_h + b.foot_f * math.sin(theta) + b.foot_d * math.cos(theta)
    hb = math.sqrt(max(b.shin**2 - (a_z - knee_r) ** 2, 1e-4))
    d_f = 0.97 * math.hypot(b.thigh, b.shin)
    hf = math.sqrt(max(d_f**2 - (z_h - ANKLE_TO_SOLE) ** 2, 1e-4))
    x_h = -hf  # the front foot stays; the hips go back over the kneeling knee
    ankle_x = x_h - hb
    toe_dx = ankle_x + b.foot_f * math.cos(theta) - b.foot_d * math.sin(theta) - b.foot_f
    hold = k.f(float(np.clip(0.6 * p.seconds, 1.0, 3.0)))
    t0 = B + k.f(0.05)
    t1 = t0 + k.f(1.5) + hold
    n = t1 + k.f(1.6) + B
    part = _Part("kneel", p, n)
    t = part.t
    part.swing(f, t0, t0 + k.f(0.75), dx=toe_dx, pitch=theta, lift=0.05 * b.s)
    off = _keys(t, [t0, t0 + k.f(1.2), t1, t1 + k.f(0.8), t1 + k.f(1.5)], [0, x_h, x_h, 0.45 * x_h, 0])
    dzc = _keys(t, [t0 + k.f(0.2), t0 + k.f(1.45), t1 + k.f(0.1), t1 + k.f(1.5)], [0, z_h - b.z0, z_h - b.z0, 0])
    part.add("off_fwd", off)
    part.add("dz", dzc)
    part.add("sp_pitch", 0.12 * (dzc / (z_h - b.z0)))
    part.swing(f, t1 + k.f(0.55), t1 + k.f(1.3), lift=0.06 * b.s)
    part.arm("both", flex=0.3 * (dzc / (z_h - b.z0)), elbow=0.5 * (dzc / (z_h - b.z0)))
    return part


def _kick(b, p, k, rng):
    B = k.B
    f = _foot(p.side)
    sg = _sgn(p.side)
    tk = k.f(0.65 / p.speed)
    gap = k.f(0.35)
    t0 = B + k.f(0.35)
    n = t0 + p.reps * (tk + gap) + k.f(0.1) + B
    part = _Part("kick", p, n)
    t = part.t
    L, a = b.leg, p.amplitude
    bump = (0.4 * L * a, 0.0, 0.45 * L * a) if p.direction == "forward" else (0.05 * L, sg * 0.5 * L * a, 0.42 * L * a)
    lean = np.zeros(part.n)
    for i in range(p.reps):
        ti = t0 + i * (tk + gap)
        part.swing(f, ti, ti + tk, lift=0.0, bump=bump, rise=0.4, pbump=0.6)
        lean += _win(t, ti, ti + tk, 0.35 * tk)
    part.add("off_lat", -sg * 0.85 * b.stance_w * _win(t, 0.0, part.n, B + k.f(0.3)))
    part.add("sp_pitch", (-0.15 if p.direction == "forward" else 0.0) * lean)
    part.add("sp_roll", (-sg * 0.25 if p.direction == "side" else 0.0) * lean)
    part.arm("both", flex=0.7, azim=1.3, elbow=0.4)
    return part


def _spin(b, p, k, rng):
    turns = p.reps
    part = _gait(
        "spin",
        b,
        p,
        k,
        rng,
        turn=_sgn(p.direction) * 2 * np.pi * turns,
        run=max(0.1, turns * 1.3 / p.speed - 0.5),
        stride=0.55,
        duty=0.55,
        lift=0.05 * b.s,
        alpha=0.5,
        first=_foot(p.direction),
    )
    part.arm("both", flex=1.2 * p.amplitude, azim=1.4, elbow=0.3)
    return part


def _balance(b, p, k, rng):
    B = k.B
    f = _foot(p.side)
    o = 1 - f
    sg = _sgn(p.side)
    hold = k.f(float(np.clip(p.seconds, 1.5, 4.0)))
    ta = B + k.f(0.4)
    tb = ta + hold + k.f(0.8)
    n = tb + k.f(0.35) + B
    part = _Part("balance", p, n)
    t = part.t
    L = b.leg
    a = p.amplitude
    bump = (0.2 * L, 0.0, 0.42 * L * a) if p.direction == "forward" else (-0.3 * L, 0.0, 0.3 * L * a)
    part.swing(o, ta, tb, bump=bump, rise=k.f(0.45) / (tb - ta), pbump=0.3)
    part.add("off_lat", sg * 0.95 * b.stance_w * _win(t, 0.0, part.n, B + k.f(0.35)))
    w = _win(t, ta, tb, k.f(0.5))
    part.arm("both", flex=1.45 * w, azim=1.5 * w, elbow=0.1)
    part.add("sp_roll", 0.03 * np.sin(2 * np.pi * t / k.f(1.7)) * w)
    return part


def _stretch(b, p, k, rng):
    B = k.B
    P = k.f(3.2 / p.speed)
    part = _Part("stretch", p, B + p.reps * P + B)
    u = _cyc(part.t, B, P, p.reps, [0, 0.3, 0.7, 1.0], [0, 1, 1, 0])
    if p.direction == "up":
        part.arm("both", flex=3.0 * u, azim=0.3 * u, elbow=0.05)
        part.add("sp_pitch", -0.12 * u)
        part.add("nk_pitch", -0.2 * u)
    else:
        part.arm("both", flex=2.9 * u, azim=0.5 * u)
        part.add("sp_roll", _sgn(p.side) * 0.4 * p.amplitude * u)
        part.add("off_lat", -_sgn(p.side) * 0.03 * u)
    return part


def _twist(b, p, k, rng):
    B = k.B
    P = k.f(1.6 / p.speed)
    t0 = B + k.f(0.4)
    part = _Part("twist", p, t0 + p.reps * P + k.f(0.4) + B)
    t = part.t
    w = _win(t, B, part.n - B, k.f(0.4))
    osc = np.sin(2 * np.pi * np.clip(t - t0, 0, p.reps * P) / P)
    part.add("sp_yaw", 0.6 * p.amplitude * osc)
    part.add("nk_yaw", 0.25 * osc)
    part.arm("both", flex=1.2 * w, azim=0.5 * w, elbow=1.6 * w)
    return part


def _toe_touch(b, p, k, rng):
    B = k.B
    P = k.f(3.0 / p.speed)
    part = _Part("toe_touch", p, B + p.reps * P + B)
    u = _cyc(part.t, B, P, p.reps, [0, 0.35, 0.6, 1.0], [0, 1, 1, 0])
    part.add("sp_pitch", 1.35 * p.amplitude * u)
    part.add("off_fwd", -0.1 * b.s * u)
    part.add("nk_pitch", 0.2 * u)
    part.arm("both", flex=1.45 * u, azim=-0.1 * u)
    return part


def _calf_raise(b, p, k, rng):
    B = k.B
    P = k.f(1.4 / p.speed)
    t0 = B + k.f(0.1)
    part = _Part("calf_raise", p, t0 + p.reps * P + k.f(0.1) + B)
    t = part.t
    theta = 0.6 * p.amplitude
    pitch = np.zeros(part.n)
    for i in range(p.reps):
        ti = t0 + i * P
        for f in (0, 1):
            part.pivot(f, ti, ti + 0.4 * P, theta)
            part.pivot(f, ti + 0.6 * P, ti + P, 0.0)
        pitch += theta * (_ss((t - ti) / (0.4 * P)) - _ss((t - ti - 0.6 * P) / (0.4 * P)))
    part.add("dz", _ankle_rise(b, pitch))
    part.arm("both", flex=0.15, azim=0.8)
    return part


def _lean(b, p, k, rng):
    B = k.B
    P = k.f(2.4 / p.speed)
    part = _Part("lean", p, B + p.reps * P + B)
    u = _cyc(part.t, B, P, p.reps, [0, 0.35, 0.65, 1.0], [0, 1, 1, 0])
    sg = _sgn(p.direction)
    part.add("sp_roll", sg * 0.35 * p.amplitude * u)
    part.add("off_lat", -sg * 0.03 * b.s * u)
    part.add("nk_roll", sg * 0.1 * u)
    return part


def _stomp(b, p, k, rng):
    B = k.B
    f = _foot(p.side)
    sg = _sgn(p.side)
    P = k.f(0.9 / p.speed)
    t0 = B + k.f(0.3)
    part = _Part("stomp", p, t0 + p.reps * P + k.f(0.1) + B)
    for i in range(p.reps):
        ti = t0 + i * P
        part.swing(f, ti, ti + 0.6 * P, lift=0.18 * b.s * p.amplitude, rise=0.5, pbump=-0.1)
    part.add("off_lat", -sg * 0.6 * b.stance_w * _win(part.t, 0.0, part.n, B + k.f(0.3)))
    part.add("sp_pitch", 0.1)
    part.arm("both", flex=0.3, elbow=1.0)
    return part


# --------------------------------------------------------------------------------------- arms


def _raise_time(p, k, active: float):
    """Frames: B, 0.5 s raise, `active` frames, 0.5 s lower, B."""
    B = k.B
    r = k.f(0.5 / p.speed**0.5)
    n = B + r + active + r + B
    return n, r


def _wave(b, p, k, rng):
    f = 2.0 * p.speed
    active = k.f(p.reps / f)
    n, r = _raise_time(p, k, active)
    part = _Part("wave", p, n)
    t = part.t
    B = k.B
    u = _win(t, B, n - B, r)
    tw = B + r
    osc = np.sin(2 * np.pi * f * np.clip(t - tw, 0, active) / k.fps)
    part.arm(p.side, flex=1.95 * u, azim=1.25 * u, elbow=1.45 * u + 0.35 * p.amplitude * osc)
    if p.side != "both":
        part.add("nk_yaw", _sgn(p.side) * 0.15 * u)
    return part


def _raise(name, b, p, k, rng, side):
    hold = k.f(float(np.clip(0.3 * p.seconds, 0.5, 1.5)))
    P = k.f(1.0 / p.speed) + hold
    B = k.B
    part = _Part(name, p, B + p.reps * P + B)
    q = 0.5 * k.f(1.0 / p.speed) / P
    u = _cyc(part.t, B, P, p.reps, [0, q, 1 - q, 1.0], [0, 1, 1, 0])
    flex, azim = {"up": (2.95, 0.25), "forward": (1.55, 0.05), "sideways": (1.55, 1.55)}[p.direction]
    part.arm(side, flex=flex * u, azim=azim * u, elbow=0.05)
    return part


def _raise_arm(b, p, k, rng):
    return _raise("raise_arm", b, p, k, rng, p.side)


def _raise_arms(b, p, k, rng):
    return _raise("raise_arms", b, p, k, rng, "both")


def _arm_point(b: Body, flex: float, elbow: float, azim: float, twist: float = 0.0) -> np.ndarray:
    """Left wrist in the spine3 frame for static arm angles (used to aim claps)."""
    Ra = _rot_zyx(np.array([azim]), np.array([-flex]), np.array([_ABD0]))[0] @ _rz(np.array([twist]))[0]
    sh = np.array(b.collar) + np.array(b.shoulder)
    return sh - b.upper_arm * Ra[:, 2] + b.forearm * (Ra @ np.array([math.sin(elbow), 0.0, -math.cos(elbow)]))


def _clap(b, p, k, rng):
    f = 2.2 * p.speed
    active = k.f(p.reps / f)
    n, r = _raise_time(p, k, active)
    part = _Part("clap", p, n)
    t = part.t
    B = k.B
    u = _win(t, B, n - B, r)
    flex, elbow = 1.25, 0.55
    # azimuth where the wrists meet 3.5 cm off the midline: y(a) = y0 + A sin a + C cos a
    w0 = _arm_point(b, flex, elbow, 0.0)
    w90 = _arm_point(b, flex, elbow, math.pi / 2)
    y0 = np.array(b.collar)[1] + np.array(b.shoulder)[1]
    v0, v90 = w0 - np.array(b.collar) - np.array(b.shoulder), w90 - np.array(b.collar) - np.array(b.shoulder)
    C, A = v0[1], v90[1]
    R, phi = math.hypot(A, C), math.atan2(C, A)
    meet = math.asin(float(np.clip((0.035 - y0) / R, -1, 1))) - phi
    a_open = 0.35
    tc = B + r
    osc = 0.5 + 0.5 * np.cos(2 * np.pi * f * np.clip(t - tc, 0, active) / k.fps)
    part.arm("both", flex=flex * u, elbow=elbow * u, azim=u * (meet + (a_open - meet) * osc))
    return part


def _punch(b, p, k, rng):
    Pp = k.f(0.55 / p.speed)
    active = p.reps * Pp
    n, r = _raise_time(p, k, active)
    part = _Part("punch", p, n)
    t = part.t
    B = k.B
    u = _win(t, B, n - B, r)
    tc = B + r
    sides = ["l", "r"] if p.side == "both" else [_sides(p.side)[0]]
    ext = {s: np.zeros(part.n) for s in ("l", "r")}
    for i in range(p.reps):
        s = sides[i % len(sides)]
        ti = tc + i * Pp
        ext[s] += _keys(t, [ti, ti + 0.35 * Pp, ti + Pp], [0, 1, 0])
    for s in ("l", "r"):
        e = ext[s]
        part.add(f"{s}_flex", u * 0.55 + (1.5 - 0.55) * e)
        part.add(f"{s}_azim", -0.15 * u - 0.1 * e)
        part.add(f"{s}_elbow", 2.1 * u * (1 - e) + 0.05 * e)
        part.add(f"{s}_twist", -0.4 * u * (1 - e))
        part.add("sp_yaw", -(1.0 if s == "l" else -1.0) * 0.25 * e)
    return part


def _point(b, p, k, rng):
    hold = k.f(float(np.clip(0.4 * p.seconds, 1.0, 2.0)))
    n, r = _raise_time(p, k, hold)
    part = _Part("point", p, n)
    u = _win(part.t, k.B, n - k.B, r)
    flex, azim = {"forward": (1.5, 0.05), "up": (2.6, 0.2), "side": (1.5, 1.5)}[p.direction]
    part.arm(p.side, flex=flex * u, azim=azim * u, elbow=0.05)
    if p.direction == "side":
        part.add("nk_yaw", _sgn(p.side) * 0.6 * u)
    if p.direction == "up":
        part.add("nk_pitch", -0.3 * u)
    return part


def _reach(b, p, k, rng):
    B = k.B
    P = k.f(2.0 / p.speed + 0.5)
    part = _Part("reach", p, B + p.reps * P + B)
    u = _cyc(part.t, B, P, p.reps, [0, 0.35, 0.65, 1.0], [0, 1, 1, 0])
    if p.direction == "forward":
        part.arm(p.side, flex=1.5 * u, azim=0.0)
        part.add("sp_pitch", 0.25 * u)
        part.add("off_fwd", -0.03 * u)
    elif p.direction == "up":
        part.arm(p.side, flex=2.95 * u, azim=0.2 * u)
        part.add("sp_pitch", -0.05 * u)
    else:
        part.arm(p.side, flex=1.2 * u, azim=0.1 * u)
        part.add("sp_pitch", 0.9 * u)
        part.add("nk_pitch", 0.2 * u)
        part.add("off_fwd", -0.06 * b.s * u)
        part.add("dz", -0.1 * b.s * u)
    return part


def _arm_circles(b, p, k, rng):
    f = 1.1 * p.speed
    active = k.f(p.reps / f)
    n, r = _raise_time(p, k, active)
    part = _Part("arm_circles", p, n)
    t = part.t
    B = k.B
    u = _win(t, B, n - B, r)
    tc = B + r
    w = _win(t, tc - k.f(0.15), tc + active + k.f(0.15), k.f(0.3))
    phi = 2 * np.pi * f * (t - tc) / k.fps
    rad = 0.35 * p.amplitude
    d = 1.0 if p.direction == "forward" else -1.0
    flex = np.pi / 2 * u + rad * (np.cos(phi) - 1.0) * w
    azim = np.pi / 2 * u - d * rad * np.sin(phi) * w  # forward circles: the arm moves forward at the top
    part.arm(p.side, flex=flex, azim=azim, elbow=0.05)
    return part


def _shrug(b, p, k, rng):
    B = k.B
    P = k.f(1.1 / p.speed)
    part = _Part("shrug", p, B + k.f(0.1) + p.reps * P + B)
    u = _cyc(part.t, B + k.f(0.05), P, p.reps, [0, 0.3, 0.55, 1.0], [0, 1, 1, 0])
    part.arm("both", shrug=0.3 * p.amplitude * u, elbow=0.3 * u, flex=0.1 * u)
    part.add("nk_pitch", -0.05 * u)
    return part


def _conduct(b, p, k, rng):
    f = 1.4 * p.speed
    active = k.f(p.reps / f)
    n, r = _raise_time(p, k, active)
    part = _Part("conduct", p, n)
    t = part.t
    B = k.B
    u = _win(t, B, n - B, r)
    tc = B + r
    ph = 2 * np.pi * f * np.clip(t - tc, 0, active) / k.fps
    a = p.amplitude
    part.arm(
        p.side,
        flex=1.15 * u + 0.22 * a * np.sin(ph),
        azim=0.55 * u + 0.18 * a * np.sin(0.5 * ph),
        elbow=1.3 * u + 0.2 * np.sin(ph + 0.5),
    )
    return part


def _throw(b, p, k, rng):
    B = k.B
    sg = _sgn(p.side)
    s = _sides(p.side)[0]
    o = "r" if s == "l" else "l"
    sp = p.speed**0.5
    ts = np.array([0.0, 0.6, 0.95, 1.25, 1.9]) / sp  # wind-up, release (wrist peaks near 10 m/s), follow-through, rest
    P = k.f(ts[-1] + 0.2)
    part = _Part("throw", p, B + p.reps * P + B)
    t = part.t
    keys = {
        f"{s}_flex": [0, 2.5, 1.7, 0.7, 0],
        f"{s}_azim": [0, 1.9, 0.1, -0.6, 0],
        f"{s}_elbow": [0, 1.7, 0.3, 0.4, 0],
        f"{s}_twist": [0, 0.9, 0.0, -0.3, 0],
        "sp_yaw": [0, sg * 0.45, -sg * 0.35, -sg * 0.4, 0],
        "sp_pitch": [0, -0.1, 0.25, 0.35, 0],
        f"{o}_flex": [0, 1.2, 0.6, 0.3, 0],
        f"{o}_azim": [0, 0.3, 0.3, 0.3, 0],
    }
    for i in range(p.reps):
        tk = B + i * P + k.f(ts)
        for key, vs in keys.items():
            part.add(key, _keys(t, tk, np.array(vs) * (p.amplitude if key.endswith("_yaw") else 1.0)))
    return part


def _hold_pose(name, b, p, k, side, **pose):
    """Raise into a static arm pose, hold, lower (poses fitted to wrist/elbow targets on a 1.75 m body)."""
    hold = k.f(float(np.clip(0.5 * p.seconds, 1.0, 3.0)))
    n, r = _raise_time(p, k, hold)
    part = _Part(name, p, n)
    u = _win(part.t, k.B, n - k.B, r * 1.3)
    part.arm(side, **{key: v * u for key, v in pose.items()})
    return part


def _cross_arms(b, p, k, rng):
    return _hold_pose("cross_arms", b, p, k, "both", flex=0.5, azim=-0.8, twist=-0.7, elbow=1.2)


def _salute(b, p, k, rng):
    return _hold_pose("salute", b, p, k, p.side, flex=2.1, azim=0.4, twist=-0.7, elbow=2.0)


def _hands_on_hips(b, p, k, rng):
    return _hold_pose("hands_on_hips", b, p, k, "both", flex=0.7, azim=1.8, twist=-3.1, elbow=1.7)


def _flap_arms(b, p, k, rng):
    f = 1.3 * p.speed
    active = k.f(p.reps / f)
    n, r = _raise_time(p, k, active)
    part = _Part("flap_arms", p, n)
    t = part.t
    B = k.B
    u = _win(t, B, n - B, r)
    tc = B + r
    osc = -np.cos(2 * np.pi * f * np.clip(t - tc, 0, active) / k.fps)
    part.arm("both", flex=u * (0.95 + 0.75 * p.amplitude * osc), azim=1.5 * u, elbow=0.15)
    return part


def _look_around(b, p, k, rng):
    B = k.B
    P = k.f(2.6 / p.speed)
    part = _Part("look_around", p, B + p.reps * P + B)
    sg = _sgn(p.direction) * 0.9 * p.amplitude
    y = _cyc(part.t, B, P, p.reps, [0, 0.2, 0.38, 0.62, 0.8, 1.0], [0, sg, sg, -sg, -sg, 0])
    part.add("nk_yaw", y)
    part.add("sp_yaw", 0.25 * y)
    return part


def _sit_down(b, p, k, rng):
    B = k.B
    hold = k.f(float(np.clip(p.seconds, 1.5, 4.0)))
    t0 = B
    t1 = t0 + k.f(1.3) + hold
    stand = p.direction == "stand"
    n = (t1 + k.f(1.3) if stand else t1) + B
    part = _Part("sit_down", p, n)
    t = part.t
    hip_z = ANKLE_TO_SOLE + b.shin + 0.01
    ts = [t0, t0 + k.f(0.6), t0 + k.f(1.3)] + ([t1, t1 + k.f(0.6), t1 + k.f(1.3)] if stand else [n + 1])
    u = _keys(t, ts, [0, 0.6, 1, 1, 0.4, 0][: len(ts)] if stand else [0, 0.6, 1, 1])
    lean = _keys(t, ts, [0, 0.45, 0.1, 0.1, 0.45, 0][: len(ts)] if stand else [0, 0.45, 0.1, 0.1])
    part.add("off_fwd", -0.95 * b.thigh * u)
    part.add("dz", (hip_z - b.z0) * u)
    part.add("sp_pitch", lean)
    part.arm("both", flex=0.7 * u, elbow=0.9 * u)
    part.meta["keep_end"] = not stand
    return part


def _lie_down(b, p, k, rng):
    B = k.B
    hold = k.f(float(np.clip(p.seconds, 1.5, 4.0)))
    n = B + k.f(1.6) + hold + B
    part = _Part("lie_down", p, n)
    part.meta.update(rot=(B, B + k.f(1.6)), z_bed=float(rng.uniform(0.45, 0.75)), keep_end=True)
    return part


# ------------------------------------------------------------------------------------ registry

_S_LR = ("left", "right")
_S_LRB = ("left", "right", "both")


def _spec(name, category, render, **kw):
    return name, ActionSpec(name=name, category=category, render=render, **kw)


ACTIONS: dict[str, ActionSpec] = dict(
    [
        _spec("walk", "locomotion", _walk, directions=("forward",), speed=(0.7, 1.3)),
        _spec("jog", "locomotion", _jog, directions=("forward",), speed=(0.8, 1.2)),
        _spec("run", "locomotion", _run, directions=("forward",), speed=(0.85, 1.2)),
        _spec("walk_backwards", "locomotion", _walk_backwards, directions=("backward",), speed=(0.7, 1.2)),
        _spec("sidestep", "locomotion", _sidestep, directions=_S_LR, speed=(0.7, 1.25)),
        _spec("turn_in_place", "locomotion", _turn_in_place, directions=_S_LR, speed=(0.7, 1.3)),
        _spec("walk_circle", "locomotion", _walk_circle, directions=_S_LR, speed=(0.8, 1.2), amplitude=(0.85, 1.3)),
        _spec("march", "locomotion", _march, directions=("in place", "forward"), speed=(0.8, 1.25)),
        _spec(
            "crouch_walk",
            "locomotion",
            _crouch_walk,
            directions=("forward",),
            speed=(0.75, 1.2),
            amplitude=(0.85, 1.15),
        ),
        _spec(
            "hop",
            "locomotion",
            _hop,
            directions=("in place", "forward"),
            sides=_S_LR,
            reps=(3, 8),
            speed=(0.85, 1.2),
            amplitude=(0.7, 1.3),
        ),
        _spec("skip", "locomotion", _skip, directions=("forward",), speed=(0.8, 1.2)),
        _spec("tiptoe", "locomotion", _tiptoe, directions=("forward",), speed=(0.75, 1.25), amplitude=(0.85, 1.15)),
        _spec(
            "step",
            "locomotion",
            _step,
            directions=("forward", "backward", "left", "right"),
            reps=(1, 2),
            speed=(0.8, 1.25),
        ),
        _spec("squat", "whole_body", _squat, reps=(1, 4), speed=(0.75, 1.3), amplitude=(0.75, 1.3)),
        _spec(
            "lunge",
            "whole_body",
            _lunge,
            directions=("forward",),
            sides=_S_LR,
            reps=(1, 3),
            speed=(0.8, 1.25),
            amplitude=(0.85, 1.15),
        ),
        _spec("jump_in_place", "whole_body", _jump_in_place, reps=(1, 4), amplitude=(0.7, 1.4)),
        _spec("jump_forward", "whole_body", _jump_forward, directions=("forward",), reps=(1, 3), amplitude=(0.7, 1.3)),
        _spec("jumping_jacks", "whole_body", _jumping_jacks, reps=(2, 8), speed=(0.8, 1.25)),
        _spec("bow", "whole_body", _bow, reps=(1, 2), speed=(0.75, 1.3), amplitude=(0.6, 1.45)),
        _spec("kneel", "whole_body", _kneel, sides=_S_LR, speed=(0.8, 1.2)),
        _spec(
            "kick",
            "whole_body",
            _kick,
            directions=("forward", "side"),
            sides=_S_LR,
            reps=(1, 3),
            amplitude=(0.75, 1.25),
        ),
        _spec("spin", "whole_body", _spin, directions=_S_LR, reps=(1, 2), speed=(0.8, 1.25)),
        _spec("balance", "whole_body", _balance, directions=("forward", "back"), sides=_S_LR),
        _spec(
            "stretch",
            "whole_body",
            _stretch,
            directions=("up", "side"),
            sides=_S_LR,
            reps=(1, 2),
            side_only_for=("side",),
        ),
        _spec("twist", "whole_body", _twist, reps=(2, 5)),
        _spec("toe_touch", "whole_body", _toe_touch, reps=(1, 3), amplitude=(0.85, 1.15)),
        _spec("calf_raise", "whole_body", _calf_raise, reps=(2, 6)),
        _spec("lean", "whole_body", _lean, directions=_S_LR, reps=(1, 2)),
        _spec("stomp", "whole_body", _stomp, sides=_S_LR, reps=(2, 5)),
        _spec("wave", "arms", _wave, sides=_S_LRB, reps=(2, 6)),
        _spec("raise_arm", "arms", _raise_arm, directions=("up", "forward", "sideways"), sides=_S_LR, reps=(1, 2)),
        _spec(
            "raise_arms", "arms", _raise_arms, directions=("up", "forward", "sideways"), sides=("both",), reps=(1, 2)
        ),
        _spec("clap", "arms", _clap, reps=(3, 8)),
        _spec("punch", "arms", _punch, sides=_S_LRB, reps=(2, 6)),
        _spec("point", "arms", _point, directions=("forward", "up", "side"), sides=_S_LR),
        _spec("reach", "arms", _reach, directions=("forward", "up", "down"), sides=_S_LRB, reps=(1, 2)),
        _spec("arm_circles", "arms", _arm_circles, directions=("forward", "backward"), sides=_S_LRB, reps=(3, 8)),
        _spec("shrug", "arms", _shrug, reps=(1, 4)),
        _spec("conduct", "arms", _conduct, sides=_S_LRB, reps=(4, 10)),
        _spec("throw", "arms", _throw, sides=_S_LR, reps=(1, 2)),
        _spec("cross_arms", "arms", _cross_arms),
        _spec("salute", "arms", _salute, sides=_S_LR),
        _spec("flap_arms", "arms", _flap_arms, reps=(3, 8)),
        _spec("hands_on_hips", "arms", _hands_on_hips),
        _spec("look_around", "arms", _look_around, directions=_S_LR, reps=(1, 2)),
    ]
)
ACTION_NAMES: tuple[str, ...] = tuple(ACTIONS)

# Motions that only infeasible clips contain (they need support that is not there).
_DEFECT_ACTIONS: dict[str, ActionSpec] = dict(
    [
        _spec("sit_down", "whole_body", _sit_down, directions=("stand", "stay")),
        _spec("lie_down", "whole_body", _lie_down),
        _spec("climb_stairs", "locomotion", _climb_stairs, directions=("up",), reps=(3, 8), speed=(0.8, 1.2)),
    ]
)
# Slow enough that a 3-5x time compression stays under check_clip's teleport limit.
_CALM = tuple(
    n
    for n in ACTION_NAMES
    if n
    not in {
        "run",
        "jog",
        "skip",
        "hop",
        "jump_in_place",
        "jump_forward",
        "jumping_jacks",
        "kick",
        "spin",
        "stomp",
        "throw",
        "punch",
        "flap_arms",
        "wave",
        "clap",
        "arm_circles",
        "conduct",
        "march",
        "walk_circle",
        "lunge",
    }
)


def sample_params(spec: ActionSpec, rng: np.random.Generator, cfg: SynthConfig) -> Params:
    speed = float(rng.uniform(*spec.speed))
    amplitude = float(rng.uniform(*spec.amplitude))
    direction = str(spec.directions[int(rng.integers(len(spec.directions)))])
    side = str(spec.sides[int(rng.integers(len(spec.sides)))])
    if spec.side_only_for and direction not in spec.side_only_for:
        side = "none"
    reps = int(rng.integers(spec.reps[0], spec.reps[1] + 1))
    seconds = float(rng.uniform(cfg.min_seconds, cfg.max_seconds))
    return Params(speed=speed, amplitude=amplitude, direction=direction, side=side, reps=reps, seconds=seconds)


# ------------------------------------------------------------------------------- foot planning


class _Track:
    """One foot's timeline: contiguous stance and swing segments (frame times, world toe positions)."""

    def __init__(self, toe, yaw):
        self.seg: list[tuple] = []
        self.toe, self.yaw, self.pitch, self.t = toe, yaw, 0.0, 0.0

    def _hold(self, t):
        if t > self.t:
            x, y, z = self.toe
            self.seg.append(
                (
                    self.t,
                    t,
                    x,
                    y,
                    z,
                    x,
                    y,
                    z,
                    self.yaw,
                    self.yaw,
                    self.pitch,
                    self.pitch,
                    0.0,
                    0.0,
                    0.0,
                    0.0,
                    0.5,
                    0.0,
                    0.0,
                    0.0,
                )
            )
            self.t = t

    def pivot(self, t0, t1, pitch):
        t0 = max(t0, self.t)
        t1 = max(t1, t0 + 1.0)
        self._hold(t0)
        x, y, z = self.toe
        self.seg.append(
            (t0, t1, x, y, z, x, y, z, self.yaw, self.yaw, self.pitch, pitch, 0.0, 0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0)
        )
        self.pitch, self.t = pitch, t1

    def swing(self, t0, t1, toe, yaw, pitch=0.0, lift=0.0, bump=(0.0, 0.0, 0.0), rise=0.5, para=0, pbump=0.0):
        t0 = max(t0, self.t)
        t1 = max(t1, t0 + 2.0)
        self._hold(t0)
        x, y, z = self.toe
        self.seg.append(
            (
                t0,
                t1,
                x,
                y,
                z,
                toe[0],
                toe[1],
                toe[2],
                self.yaw,
                yaw,
                self.pitch,
                pitch,
                lift,
                bump[0],
                bump[1],
                bump[2],
                rise,
                float(para),
                pbump,
                1.0,
            )
        )
        self.toe, self.yaw, self.pitch, self.t = toe, yaw, pitch, t1

    def close_to(self, toe, yaw) -> bool:
        return math.dist(self.toe, toe) < 0.015 and abs(self.yaw - yaw) < 0.05 and self.pitch == 0.0


def _plan(parts, starts, b: Body, T: int, fps: float, bx, by, heading, cross_part: int = -1):
    """Footsteps for all parts in order -> two tracks (left, right) and the final ground height."""
    ground = [0.0]

    def neutral(f, t, dx=0.0, dy=0.0, dz=0.0, wide=0.0):  # toe and yaw of foot f placed at time t
        i = min(max(int(round(t)), 0), T - 1)
        h = float(heading[i])
        c, s = math.cos(h), math.sin(h)
        ly = (1.0 if f == 0 else -1.0) * (b.stance_w + wide) + dy
        yaw = h + (1.0 if f == 0 else -1.0) * b.toe_out  # toes turned out about the ankle
        ax, ay = float(bx[i]) + c * dx - s * ly, float(by[i]) + s * dx + c * ly
        return (ax + b.foot_f * math.cos(yaw), ay + b.foot_f * math.sin(yaw), b.toe_h + ground[0] + dz), yaw

    def world(v, h):
        c, s = math.cos(h), math.sin(h)
        return (c * v[0] - s * v[1], s * v[0] + c * v[1], v[2])

    tracks = [_Track(*neutral(0, 0)), _Track(*neutral(1, 0))]
    for pi, (part, a) in enumerate(zip(parts, starts)):
        for t0, kind, f, t1, kw in sorted(part.events, key=lambda e: (e[0], e[1], e[2])):
            tr = tracks[f]
            if kind == 1:
                tr.pivot(a + t0, a + t1, kw["pitch"])
                continue
            toe, yaw = neutral(f, a + kw.get("ref", t1), kw.get("dx", 0.0), kw.get("dy", 0.0), kw.get("dz", 0.0))
            tr.swing(
                a + t0,
                a + t1,
                toe,
                yaw,
                pitch=kw.get("pitch", 0.0),
                lift=kw.get("lift", 0.0),
                bump=world(kw.get("bump", (0.0, 0.0, 0.0)), yaw),
                rise=kw.get("rise", 0.5),
                para=kw.get("para", 0),
                pbump=kw.get("pbump", 0.0),
            )
        g = part.gait
        if g is None:
            continue
        if g["pattern"] == "hop":
            h, o = g["hop"], 1 - g["hop"]
            toe, yaw = neutral(o, a + g["t_down"])
            tracks[o].swing(
                a + g["t_up"],
                a + g["t_down"],
                toe,
                yaw,
                bump=world(g["hold_bump"], yaw),
                rise=g["hold_rise"],
                pbump=0.3,
            )
            stance = g["duty"] * g["S"]
            for tl, tland in g["hops"]:
                toe, yaw = neutral(h, a + min(tland + g["alpha"] * stance, g["tv"]))
                tracks[h].swing(a + tl, a + tland, toe, yaw, lift=g["lift"], para=1, pbump=0.3)
            continue
        S, duty = g["S"], g["duty"]
        swing_t, stance = (1 - duty) * S, duty * S
        t0, tv, te = a + g["t0"], a + g["tv"], a + g["te"]
        tip = g["tip"]
        if tip:
            for tr in tracks:
                tr.pivot(t0 - 0.42 * fps, t0 - 0.02 * fps, tip)
        climb = g["pattern"] == "climb"
        cross = pi == cross_part
        conv = [False, False]
        k = 0
        while True:
            f = g["first"] ^ (k & 1)
            tl = t0 + 0.5 * k * S
            tland = tl + swing_t
            if tland > te:
                break
            if climb:
                ground[0] = g["step_h"] * min(k + 1, g["steps"])
            dy = 0.0
            if cross and tl < tv - S:  # the foot lands on the far side of the other one
                dy = -(1.0 if f == 0 else -1.0) * (2.0 * b.stance_w + 0.08 * b.s)
            toe, yaw = neutral(f, min(tland + g["alpha"] * stance, tv), dy=dy, wide=g["width"])
            tr = tracks[f]
            if tl >= tv and math.dist(tr.toe, toe) < 0.015 and abs(tr.yaw - yaw) < 0.05:
                conv[f] = True
                if conv[0] and conv[1]:
                    break
                k += 1
                continue
            if g["heel"] > 0:
                tr.pivot(max(tl - 0.4 * stance, tr.t + 0.3 * (tl - tr.t)), tl, g["heel"])
            tr.swing(tl, tland, toe, yaw, pitch=tip, lift=g["lift"], bump=world(g["bump"], yaw), rise=g["rise"])
            if g["pattern"] == "skip":  # a small hop on the landing foot
                h0, h1 = tland + 0.1 * S, tland + 0.28 * S
                toe2, yaw2 = neutral(f, min(tland + g["alpha"] * stance + (h1 - tland), tv), wide=g["width"])
                tr.swing(h0, h1, toe2, yaw2, lift=g["hop_lift"], para=1)
            k += 1
        if tip:
            for tr in tracks:
                tr.pivot(te, te + 0.4 * fps, 0.0)
    for tr in tracks:
        tr._hold(T + 1.0)
    return tracks, ground[0]


def _raster(tr: _Track, T: int):
    """(T,3) toe, (T,) yaw, (T,) pitch, (T,) flat contact, (T,) toe contact of one foot track."""
    S = np.array(tr.seg)  # (K, 20)
    f = np.arange(T, dtype=float)
    i = np.searchsorted(S[:, 0], f, side="right") - 1
    g = S[i]  # (T, 20)
    s = np.clip((f - g[:, 0]) / np.maximum(g[:, 1] - g[:, 0], 1e-9), 0.0, 1.0)
    r = g[:, 16]
    bell = _ss(s / r) * _ss((1.0 - s) / r)
    shape = np.where(g[:, 17] > 0, 4.0 * s * (1.0 - s), bell)
    A, Bp = g[:, 2:5], g[:, 5:8]
    toe = A + (Bp - A) * _ss(s)[:, None] + g[:, 13:16] * shape[:, None]
    toe[:, 2] += g[:, 12] * shape
    sm = _ss(s)
    yaw = g[:, 8] + (g[:, 9] - g[:, 8]) * sm
    pitch = g[:, 10] + (g[:, 11] - g[:, 10]) * sm + g[:, 18] * shape
    stance = g[:, 19] == 0
    flat = stance & (g[:, 10] == 0) & (g[:, 11] == 0)
    return toe, yaw, pitch, flat, stance


# ---------------------------------------------------------------------------------- kinematics


def _rz(a):
    """(T,) -> (T, 3, 3) rotations about z."""
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    R[..., 0, 0], R[..., 1, 1], R[..., 1, 2], R[..., 2, 1], R[..., 2, 2] = 1.0, c, -s, s, c
    return R


def _rot_zyx(a, b, c):
    """Rz(a) @ Ry(b) @ Rx(c) for (T,) angle arrays -> (T, 3, 3)."""
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    R = np.empty(np.shape(a) + (3, 3))
    R[..., 0, 0] = ca * cb
    R[..., 0, 1] = ca * sb * sc - sa * cc
    R[..., 0, 2] = ca * sb * cc + sa * sc
    R[..., 1, 0] = sa * cb
    R[..., 1, 1] = sa * sb * sc + ca * cc
    R[..., 1, 2] = sa * sb * cc - ca * sc
    R[..., 2, 0] = -sb
    R[..., 2, 1] = cb * sc
    R[..., 2, 2] = cb * cc
    return R


def _mv(R, v):
    """(T,3,3) @ (T,3) -> (T,3)."""
    return np.einsum("tij,tj->ti", R, v)


def _ik(hip, target, pole, l1, l2):
    """Analytic two-bone IK: knee and reached ankle (T, 3) for hip and ankle target (T, 3)."""
    d = target - hip
    D0 = np.linalg.norm(d, axis=-1)
    dh = d / np.maximum(D0, 1e-9)[:, None]
    D = np.clip(D0, abs(l1 - l2) + 1e-4, (l1 + l2) * (1.0 - 1e-6))
    cos_a = np.clip((l1 * l1 + D * D - l2 * l2) / (2.0 * l1 * D), -1.0, 1.0)
    sin_a = np.sqrt(1.0 - cos_a * cos_a)
    n = pole - np.sum(pole * dh, axis=-1, keepdims=True) * dh
    nn = np.linalg.norm(n, axis=-1, keepdims=True)
    n = np.where(nn > 1e-6, n / np.maximum(nn, 1e-9), np.array([0.0, 0.0, 1.0]))
    knee = hip + l1 * (cos_a[:, None] * dh + sin_a[:, None] * n)
    return knee, hip + D[:, None] * dh


_SPINE_W = ((0.3, 0.45, 0.35), (0.35, 0.3, 0.35), (0.35, 0.25, 0.3))  # (yaw, pitch, roll) share per spine joint


def _kinematics(b: Body, C, bx, by, heading, feet):
    """Channels + root path + foot rasters -> joints (T, 22, 3) and the reached ankles' error (T, 2)."""
    T = C.shape[0]

    def ch(name):
        return C[:, _C[name]]

    fv, ank_t = [], []
    for toe, yaw, pitch, _, _ in feet:
        cp, sp = np.cos(pitch), np.sin(pitch)
        fx = b.foot_f * cp - b.foot_d * sp
        v = np.stack([np.cos(yaw) * fx, np.sin(yaw) * fx, -b.foot_f * sp - b.foot_d * cp], -1)
        fv.append(v)
        ank_t.append(toe - v)
    support = np.minimum(feet[0][0][:, 2], feet[1][0][:, 2]) - b.toe_h  # lowest foot's lift off z=0
    ch_, sh_ = np.cos(heading), np.sin(heading)
    of, ol = ch("off_fwd"), ch("off_lat")
    rx = bx + ch_ * of - sh_ * ol
    ry = by + sh_ * of + ch_ * ol
    rz = b.z0 + ch("dz") + support
    pyaw = heading + ch("pelvis_yaw")
    cy, sy = np.cos(pyaw), np.sin(pyaw)
    # the pelvis turns about the hip centre: its yaw, its tilt (own channel plus a share of every trunk
    # bend: people hinge at the hips as well as the spine) and its roll (the swing side drops in gait)
    sp = ch("sp_pitch")
    tilt = b.rest_tilt + ch("pelvis_pitch") + b.hinge * sp
    Rp = _rot_zyx(pyaw, tilt, b.rest_roll + ch("pelvis_roll"))
    Lr = b.leg * 0.997  # a little short of straight: knees never snap through full extension
    lower = np.zeros(T)
    hips = []
    for f, sg in ((0, 1.0), (1, -1.0)):
        off = _mv(Rp, np.tile([0.0, sg * b.hip_w, 0.0], (T, 1)))
        hx, hy = rx + off[:, 0], ry + off[:, 1]
        hips.append((hx, hy, off[:, 2]))
        a = ank_t[f]
        zmax = a[:, 2] - off[:, 2] + np.sqrt(np.maximum(Lr * Lr - (a[:, 0] - hx) ** 2 - (a[:, 1] - hy) ** 2, 0.0))
        lower = np.maximum(lower, np.logaddexp(0.0, 150.0 * (rz - zmax)) / 150.0)  # smooth "reach the foot"
    rz = rz - lower
    P = np.empty((T, NUM_JOINTS, 3))
    pelvis = np.stack([rx, ry, rz], -1) + b.drop * Rp[:, :, 2]
    P[:, J["pelvis"]] = pelvis
    err = np.empty((T, 2))
    for f, (side, sg) in enumerate((("l", 1.0), ("r", -1.0))):
        hip = np.stack([hips[f][0], hips[f][1], rz + hips[f][2]], -1)
        fyaw = feet[f][1]
        py = np.arctan2(sy + np.sin(fyaw), cy + np.cos(fyaw)) + sg * ch(f"{side}_knee_out")
        fwd = np.stack([np.cos(py), np.sin(py), np.zeros(T)], -1)
        dh = ank_t[f] - hip
        dh /= np.maximum(np.linalg.norm(dh, axis=-1, keepdims=True), 1e-9)
        pole = fwd.copy()
        pole[:, 2] += 2.0 * np.maximum(0.0, np.sum(dh * fwd, axis=-1))  # a leg raised forward bends its knee up
        knee, ankle = _ik(hip, ank_t[f], pole, b.thigh, b.shin)
        err[:, f] = np.linalg.norm(ankle - ank_t[f], axis=-1)
        P[:, J[f"{side}_hip"]] = hip
        P[:, J[f"{side}_knee"]] = knee
        P[:, J[f"{side}_ankle"]] = ankle
        P[:, J[f"{side}_foot"]] = ankle + fv[f]
    # spine: rotations about the pelvis joint and up the chain, the bend less the pelvis' share; the
    # trunk keeps the pelvis' yaw and tilt, not its roll (people hold the chest level as the hips sway)
    sp, sr, sw = (1.0 - b.hinge) * sp - b.rest_tilt, ch("sp_roll"), ch("sp_yaw")
    R = _rot_zyx(pyaw, tilt, np.zeros(T))
    pos = pelvis
    offs = _SPINE_DIRS * np.array(b.spine)[:, None]
    for i, name in enumerate(("spine1", "spine2", "spine3")):
        wy, wp, wr = _SPINE_W[i]
        R = R @ _rot_zyx(wy * sw, wp * sp, -wr * sr)
        pos = pos + R @ offs[i]
        P[:, J[name]] = pos
    R3, spine3 = R, pos
    neck = spine3 + R3 @ offs[3]
    P[:, J["neck"]] = neck
    P[:, J["head"]] = neck + (R3 @ _rot_zyx(ch("nk_yaw"), ch("nk_pitch"), -ch("nk_roll"))) @ offs[4]
    zeros = np.zeros(T)
    for side, sg in (("l", 1.0), ("r", -1.0)):
        col_o = np.array([b.collar[0], sg * b.collar[1], b.collar[2]])
        sh_o = np.array([b.shoulder[0], sg * b.shoulder[1], b.shoulder[2]])
        shrug = ch(f"{side}_shrug")
        collar = spine3 + (R3 @ _rx(0.5 * sg * shrug)) @ col_o
        shoulder = collar + (R3 @ _rx(sg * shrug)) @ sh_o
        # upper arm: Rz(azimuth) Ry(-flexion) Rx(rest abduction) Rz(twist); the right arm mirrors the left
        Ra = R3 @ _rot_zyx(sg * ch(f"{side}_azim"), -ch(f"{side}_flex"), np.full(T, sg * _ABD0))
        Ra = Ra @ _rz(sg * ch(f"{side}_twist"))
        elbow = shoulder - b.upper_arm * Ra[:, :, 2]
        e = ch(f"{side}_elbow")
        wrist = elbow + b.forearm * _mv(Ra, np.stack([np.sin(e), zeros, -np.cos(e)], -1))
        P[:, J[f"{side}_collar"]] = collar
        P[:, J[f"{side}_shoulder"]] = shoulder
        P[:, J[f"{side}_elbow"]] = elbow
        P[:, J[f"{side}_wrist"]] = wrist
    return P, err


# -------------------------------------------------------------------------------------- defects


def _max_speed(P, fps) -> float:
    if len(P) < 2:
        return 0.0
    return float(np.sqrt((np.diff(P, axis=0) ** 2).sum(-1)).max() * fps)


def _rigid_lie(P, a, meta, b: Body, fps):
    """Rotate the body onto its back about the hip centre and carry it to bed height, from frame a on."""
    r0, r1 = a + meta["rot"][0], a + meta["rot"][1]
    i0 = int(r0)
    p0 = 0.5 * (P[i0, J["l_hip"]] + P[i0, J["r_hip"]])
    lat = P[i0, J["l_hip"]] - P[i0, J["r_hip"]]
    u = np.array([lat[0], lat[1], 0.0]) / max(math.hypot(lat[0], lat[1]), 1e-9)  # left axis
    t = np.arange(i0, len(P), dtype=float)
    w = _ss((t - r0) / (r1 - r0))
    th = -0.5 * np.pi * w
    v = P[i0:] - p0  # (t, J, 3)
    c, s = np.cos(th)[:, None, None], np.sin(th)[:, None, None]
    rot = v * c + np.cross(u, v) * s + u * (v @ u)[..., None] * (1 - c)
    lift = (meta["z_bed"] + 0.1 * b.s - p0[2]) * w
    P[i0:] = rot + p0 + np.stack([np.zeros_like(lift), np.zeros_like(lift), lift], -1)[:, None, :]


def _apply_jitter(C, rng, fps):
    noise = np.zeros_like(C)
    T = len(C)
    for _ in range(int(rng.integers(2, 6))):
        L = int(rng.integers(3, 13))
        t = int(rng.integers(0, max(1, T - L)))
        cols = rng.choice(_ANGLE_CH, size=int(rng.integers(3, 9)), replace=False)
        noise[t : t + L, cols] = rng.normal(0.0, rng.uniform(0.12, 0.3), size=(min(L, T - t), len(cols)))
        for name in ("off_fwd", "off_lat", "dz"):
            noise[t : t + L, _C[name]] = rng.normal(0.0, 0.012, size=min(L, T - t))
    return noise


def _apply_intersection(C, rng, fps):
    T = len(C)
    dur = min(rng.uniform(1.0, 2.5) * fps, T - 2)
    t0 = rng.uniform(0, max(T - dur, 1))
    t = np.arange(T, dtype=float)
    w = _win(t, t0, t0 + dur, min(0.35 * fps, dur / 2.5))[:, None]
    s = "l" if rng.random() < 0.5 else "r"
    cols = [_C[f"{s}_{key}"] for key in _ARM_KEYS]
    target = np.array([0.0, 0.75, -1.45, 0.0, 0.25])  # the arm swings into the chest and out through the belly
    C[:, cols] = C[:, cols] * (1 - w) + target * w


# ------------------------------------------------------------------------------------------ API


def _build(cfg: SynthConfig, index: int, actions=None, defect=None):
    """(clip, labels, ankle reach error (T, 2)); `actions` / `defect` force the draw (tests, debugging)."""
    rng = np.random.default_rng([cfg.seed, index])
    fps = float(cfg.fps)
    k = _K(fps, cfg.blend_seconds)
    body = sample_body(rng, cfg.height_range)
    # how this person carries themselves, from a stream of its own (the actions drawn below stay those
    # of the same seed and index): hip hinge in bends, toe-out, a resting pelvic tilt and roll, sway
    style, w = np.random.default_rng([cfg.seed, index, 1]), float(cfg.style)
    body = dataclasses.replace(
        body,
        hinge=w * float(style.uniform(0.2, 0.45)),
        toe_out=w * float(style.uniform(0.0, 0.5)),
        rest_tilt=w * float(style.uniform(-0.3, 0.15)),
        stance=1.1 + w * (float(style.uniform(1.0, 1.9)) - 1.1),
        sway=w,
        rest_roll=w * float(style.uniform(-0.12, 0.12)),
    )
    # a slow weight shift from one leg to the other: the pelvis rolls (the unloaded side drops) and
    # moves over the loaded foot, on a period of its own
    shift = (w * float(style.uniform(0.0, 0.08)), float(style.uniform(4.0, 9.0)), float(style.uniform(0, 2 * np.pi)))
    u_bad = rng.random()
    kind = INFEASIBLE_KINDS[int(rng.integers(len(INFEASIBLE_KINDS)))]
    if defect is None:
        defect = kind if u_bad < cfg.infeasible_share else ""
    n_act = int(rng.integers(cfg.min_actions, cfg.max_actions + 1))
    pool = ACTION_NAMES
    if defect == "extreme_speed":
        pool, n_act = _CALM, max(cfg.max_actions, 2)
    names: list[str] = []
    for _ in range(n_act):
        name = pool[int(rng.integers(len(pool)))]
        while names and name == names[-1]:
            name = pool[int(rng.integers(len(pool)))]
        names.append(name)
    if actions is not None:
        names = list(actions)
    specs = [ACTIONS[n] for n in names]
    extra = {"sit_on_air": "sit_down", "lie_on_air": "lie_down", "invisible_steps": "climb_stairs"}.get(defect)
    if extra:
        specs.append(_DEFECT_ACTIONS[extra])
    params = [sample_params(s, rng, cfg) for s in specs]
    parts = [s.render(body, p, k, rng) for s, p in zip(specs, params)]

    B = int(k.B)
    starts, a = [], 0
    for part in parts:
        starts.append(a)
        a += part.n - B
    T = starts[-1] + parts[-1].n
    C = np.zeros((T, len(_CH)))
    for part, a in zip(parts, starts):
        t, n = part.t, part.n
        env = _ss((t + 0.5) / B)
        if not part.meta.get("keep_end"):
            env = env * _ss((n - 0.5 - t) / B)
        for key, v in part.ch.items():
            C[a : a + n, _C[key]] += v * env
    tt = np.arange(T) / fps
    ph = rng.uniform(0, 2 * np.pi, 2)
    C[:, _C["off_fwd"]] += 0.006 * body.s * np.sin(2 * np.pi * tt / 3.7 + ph[0])  # idle sway
    C[:, _C["off_lat"]] += 0.008 * body.s * np.sin(2 * np.pi * tt / 4.9 + ph[1])
    if shift[0]:
        wave = shift[0] * np.sin(2 * np.pi * tt / shift[1] + shift[2])
        C[:, _C["pelvis_roll"]] += wave  # positive: the right side lower, the weight on the left leg
        C[:, _C["off_lat"]] += 0.5 * body.s * wave  # ~4 cm over the loaded foot at the largest shift
    heading = rng.uniform(-np.pi, np.pi) + np.cumsum(C[:, _C["yaw_rate"]]) / fps
    vf, vl = C[:, _C["v_fwd"]], C[:, _C["v_lat"]]
    c, s = np.cos(heading), np.sin(heading)
    bx = np.cumsum(c * vf - s * vl) / fps
    by = np.cumsum(s * vf + c * vl) / fps

    cross = -1
    if defect == "self_intersection":
        gaits = ("walk", "jog", "walk_backwards", "march", "tiptoe", "crouch_walk", "walk_circle")
        walking = [i for i, p in enumerate(parts) if p.name in gaits]
        if walking and rng.random() < 0.5:
            cross = walking[int(rng.integers(len(walking)))]
        else:
            _apply_intersection(C, rng, fps)
    tracks, _ = _plan(parts, starts, body, T, fps, bx, by, heading, cross)
    feet = [_raster(tr, T) for tr in tracks]
    if defect == "jitter":
        noise = _apply_jitter(C, rng, fps)
        for _ in range(6):
            P, err = _kinematics(body, C + noise, bx, by, heading, feet)
            if _max_speed(P, fps) < _MAX_SPEED:
                break
            noise *= 0.6
    else:
        P, err = _kinematics(body, C, bx, by, heading, feet)
    flat = np.stack([feet[0][3], feet[1][3]], 1)
    toe_c = np.stack([feet[0][4], feet[1][4]], 1)

    seg_bounds = [(a, a + p.n) for p, a in zip(parts, starts)]
    kf = 1.0
    if defect == "lie_on_air":
        _rigid_lie(P, starts[-1], parts[-1].meta, body, fps)
    elif defect == "floating":
        t = np.arange(T, dtype=float)
        h = rng.uniform(0.3, 1.2)
        r = (0.6 + 0.6 * h) * fps
        ta = rng.uniform(0, max(T - 2 * r, 1))
        tb = ta + rng.uniform(2.0, 6.0) * fps
        w = _ss((t - ta) / r) * (1 - _ss((t - tb) / r)) if rng.random() < 0.5 else _ss((t - ta) / r)
        P[:, :, 2] += h * w[:, None]
    elif defect == "extreme_speed":
        vmax = max(_max_speed(P, fps), 1e-3)
        kf = float(rng.uniform(3.0, 5.0))
        while True:
            kf = max(min(kf, (T - 1) / (1.05 * fps)), 1.0)
            idx = np.unique(np.round(np.arange(0.0, T - 1 + 1e-9, kf)).astype(int))
            if kf <= 1.0 or _max_speed(P[idx], fps) < _MAX_SPEED:
                break
            kf = min(kf - 0.25, _MAX_SPEED / vmax * 0.98)
        P, flat, toe_c = P[idx], flat[idx], toe_c[idx]
        seg_bounds = [(int(np.searchsorted(idx, s0)), int(np.searchsorted(idx, s1))) for s0, s1 in seg_bounds]
    elif defect == "dropped_frames":
        for _ in range(int(rng.integers(2, 6))):
            t = int(rng.integers(1, max(2, T - 3)))
            m = min(int(rng.integers(4, 16)), T - 1 - t)
            while m > 1 and np.sqrt(((P[t + m] - P[t]) ** 2).sum(-1)).max() * fps >= _MAX_SPEED:
                m -= 1
            if m > 1:
                P[t + 1 : t + m] = P[t]

    segments = tuple(
        Segment(
            name=part.name,
            category=spec.category,
            start=s0,
            end=s1,
            speed=p.speed,
            amplitude=p.amplitude,
            direction=p.direction,
            side=p.side,
            reps=p.reps,
            seconds=(s1 - s0) / fps,
            value=float(part.value),
        )
        for part, spec, p, (s0, s1) in zip(parts, specs, params, seg_bounds)
    )
    clip_id = f"synth-{cfg.seed}-{index:08d}"
    text = _captions.describe(segments, rng, cfg.captions_per_clip)
    clip = HumanClip(
        joints=P.astype(np.float32),
        fps=fps,
        captions=text,
        source="synth",
        tags=("infeasible", defect) if defect else (),
        clip_id=clip_id,
    )
    labels = ClipLabels(
        clip_id=clip_id,
        segments=segments,
        height=body.height,
        flat_contact=flat,
        toe_contact=toe_c,
        defect=defect,
        time_scale=kf,
    )
    return clip, labels, err


def make_clip_with_labels(cfg: SynthConfig, index: int) -> tuple[HumanClip, ClipLabels]:
    """Clip `index` of the stream seeded by `cfg.seed`, with its per-action segments and foot contacts.

    Deterministic from (cfg, index) alone: any batching or resumption regenerates the same arrays.
    """
    clip, labels, _ = _build(cfg, index)
    return clip, labels


def make_action_clip(cfg: SynthConfig, index: int, actions: tuple[str, ...]) -> tuple[HumanClip, ClipLabels]:
    """Clip `index` with its actions forced to `actions` (names of `ACTIONS`, in order) and no defect;
    the body and each action's parameters are still drawn from (cfg.seed, index). For probing a model
    one motion kind at a time (`experiments.tracker_skills`)."""
    unknown = [a for a in actions if a not in ACTIONS]
    if not actions or unknown:
        raise ValueError(f"actions must be a non-empty list of ACTIONS names; unknown: {unknown}")
    clip, labels, _ = _build(cfg, index, actions=tuple(actions), defect="")
    return clip, labels


def make_clip(cfg: SynthConfig, index: int) -> HumanClip:
    return _build(cfg, index)[0]


def make_batch(cfg: SynthConfig, indices) -> list[HumanClip]:
    return [make_clip(cfg, int(i)) for i in indices]


def iter_clips(cfg: SynthConfig, start: int = 0, stop: int | None = None) -> Iterator[HumanClip]:
    """Clips start, start+1, ... (forever when stop is None)."""
    i = start
    while stop is None or i < stop:
        yield make_clip(cfg, i)
        i += 1


def clips_for_hours(cfg: SynthConfig, hours: float, start: int = 0) -> Iterator[HumanClip]:
    """Clips from `start` on until their total duration reaches `hours`."""
    total = 0.0
    for clip in iter_clips(cfg, start):
        if total >= hours * 3600.0:
            return
        total += clip.duration
        yield clip
