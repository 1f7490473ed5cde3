"""Render a robot-motion file to mp4 or a contact sheet: MuJoCo's offscreen renderer, or an opencv stick figure.

The MuJoCo route draws Menagerie's `scene.xml` (the G1 meshes on a floor) with a camera that follows
the pelvis; it needs an OpenGL context (`MUJOCO_GL=egl` through Mesa, or `osmesa`). Where none can be
made, the stick-figure route projects the 17 virtual keypoints with a pinhole camera and draws them
with opencv, so a video always comes out. Frames are written by opencv's `mp4v` writer to a temporary
file that replaces the target only when complete. `contact_sheet` is one PNG of N stills evenly
spaced over the clip (a grid of at most `SHEET_COLUMNS` a row), each labelled with its time, under
the clip's caption as a title; it is written atomically too. `side_by_side` is one mp4 of the human
source (left, a stick figure of the 22 joints) beside the G1 (right, either renderer), both sampled
at the output frame times by each clip's own fps, as a video editor conforms two clips to one
timeline: linear between frames, the shorter clip holding its last frame to the longer's end.
"""

from __future__ import annotations

import numpy as np

from jaxschur.gl import configure_mujoco_gl  # noqa: E402

configure_mujoco_gl()  # before the first `import mujoco`

from jaxschur.core.io import atomic_write  # noqa: E402
from jaxschur.human import skeleton as S  # noqa: E402
from jaxschur.robot import g1  # noqa: E402
from jaxschur.robot.keypoints import BONES, KEYPOINT_NAMES  # noqa: E402
from jaxschur.robot.motion import Motion  # noqa: E402

BACKENDS = ("auto", "mujoco", "stick")


def _mujoco_frames(motion: Motion, width: int, height: int):
    import mujoco

    model = g1.load_model("scene")
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, height)
    data = mujoco.MjData(model)
    renderer = mujoco.Renderer(model, height, width)  # raises where no GL context can be made
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.distance, cam.azimuth, cam.elevation = _DIST, _AZ, -_EL
    qpos = motion.qpos

    def frames():
        try:
            for q in qpos:
                data.qpos[:] = q
                mujoco.mj_kinematics(model, data)
                cam.lookat[:] = _camera(q[:3])[1]
                renderer.update_scene(data, cam)
                # Shadows and floor reflections cost ~3x per frame under software GL (Mesa llvmpipe).
                renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
                renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
                yield renderer.render()
        finally:
            renderer.close()

    return frames()


def _project(points: np.ndarray, eye: np.ndarray, target: np.ndarray, width: int, height: int, fov_deg: float = 40.0):
    """Pinhole projection of world points (M, 3) to pixels (M, 2) for a camera at `eye` looking at `target`."""
    fwd = target - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    rel = points - eye[None]
    x, y, z = rel @ right, rel @ up, np.maximum(rel @ fwd, 1e-3)
    f = 0.5 * height / np.tan(np.radians(fov_deg) / 2)
    return np.stack([width / 2 + f * x / z, height / 2 - f * y / z], axis=-1)


_AZ, _EL, _DIST = 150.0, 15.0, 3.2  # the camera both renderers use, following the pelvis


def _camera(root: np.ndarray, look_z: float = 0.75) -> tuple[np.ndarray, np.ndarray]:
    target = np.array([root[0], root[1], look_z])
    az, el = np.radians(_AZ), np.radians(_EL)
    offset = _DIST * np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
    return target + offset, target


def draw_stick(
    points: np.ndarray, bones, names, root: np.ndarray, width: int, height: int, label: str = "", look_z: float = 0.75
) -> np.ndarray:
    """One RGB image of a stick figure (points (M, 3), bones as index pairs) on a floor grid;
    the camera looks at (root x, root y, look_z)."""
    import cv2

    eye, target = _camera(root, look_z)
    img = np.full((height, width, 3), 235, np.uint8)
    cx, cy = np.round(root[0] * 2) / 2, np.round(root[1] * 2) / 2
    for g in np.arange(-3.0, 3.01, 0.5):  # floor grid around the figure
        for a, b in (([cx + g, cy - 3, 0], [cx + g, cy + 3, 0]), ([cx - 3, cy + g, 0], [cx + 3, cy + g, 0])):
            p = _project(np.array([a, b], float), eye, target, width, height)
            cv2.line(img, tuple(int(v) for v in p[0]), tuple(int(v) for v in p[1]), (205, 205, 205), 1, cv2.LINE_AA)
    px = _project(points.astype(float), eye, target, width, height)
    for i, j in bones:
        n = names[j]
        left, right = n.startswith(("left", "l_")), n.startswith(("right", "r_"))
        color = (40, 90, 200) if left else (200, 80, 40) if right else (60, 60, 60)
        cv2.line(img, tuple(int(v) for v in px[i]), tuple(int(v) for v in px[j]), color, 4, cv2.LINE_AA)
    for p in px:
        cv2.circle(img, (int(p[0]), int(p[1])), 5, (30, 30, 30), -1, cv2.LINE_AA)
    if label:
        cv2.putText(img, label[:80], (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (20, 20, 20), 1, cv2.LINE_AA)
    return img


def _stick_frames(motion: Motion, width: int, height: int):
    caption = motion.text[0] if motion.text else ""
    for t in range(motion.num_frames):
        yield draw_stick(
            motion.keypoint_pos[t],
            BONES,
            KEYPOINT_NAMES,
            motion.root_pos[t],
            width,
            height,
            f"{t / motion.fps:5.2f}s  {caption}",
        )


def render_motion(motion: Motion, out, *, width: int = 640, height: int = 480, backend: str = "auto") -> str:
    """Write `motion` as an mp4 at its own fps. Returns the backend used ("mujoco" or "stick")."""
    frames, used = _robot_frames(motion, width, height, backend, stick=_stick_frames)
    _write_mp4(out, frames, motion.fps, (width, height))
    return used


def _write_mp4(out, frames, fps: float, size: tuple[int, int]) -> None:
    """RGB frames (H, W, 3), size (W, H), to an mp4 at `fps` by opencv's mp4v writer: a temp file beside
    `out`, renamed onto it only when every frame is in."""

    def write(tmp: str) -> None:
        import cv2

        writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), float(fps), tuple(size))
        if not writer.isOpened():
            raise RuntimeError("opencv could not open an mp4 writer (mp4v); is opencv built with video I/O?")
        try:
            for rgb in frames:
                writer.write(np.ascontiguousarray(rgb[..., ::-1]))  # RGB -> BGR
        finally:
            writer.release()

    atomic_write(out, write, suffix=".mp4")


def _robot_frames(motion: Motion, width: int, height: int, backend: str, stick=None):
    """RGB frames (H, W, 3) of every frame of `motion`: MuJoCo offscreen for "auto" where a GL context
    exists (required for "mujoco"), else `stick(motion, width, height)` (default: unlabelled stick
    figures). Returns (frame iterator, renderer used)."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown render backend {backend!r}; choose from {BACKENDS}")
    if backend in ("auto", "mujoco"):
        try:
            return _mujoco_frames(motion, width, height), "mujoco"
        except Exception as e:  # no GL context: EGL/OSMesa missing, no display
            if backend == "mujoco":
                raise RuntimeError(
                    f"MuJoCo offscreen rendering is unavailable ({type(e).__name__}: {e}); "
                    "set MUJOCO_GL=egl or osmesa, or use --backend stick"
                ) from e
    if stick is not None:
        return stick(motion, width, height), "stick"

    frames = (
        draw_stick(motion.keypoint_pos[t], BONES, KEYPOINT_NAMES, motion.root_pos[t], width, height)
        for t in range(motion.num_frames)
    )
    return frames, "stick"


def _at_times(num_frames: int, fps: float, out_fps: float, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Source frames i0, i1 (n,) and the weight w (n,) of i1 at the output times k / out_fps, k < n;
    past the clip's last frame it holds (i0 = i1 = T - 1)."""
    s = np.round(np.arange(n) * (fps / out_fps), 9)  # in source frames, rounded so 3 * 20/30 is frame 2, not 1.999
    s = np.clip(s, 0, num_frames - 1)
    i0 = np.floor(s).astype(int)
    return i0, np.minimum(i0 + 1, num_frames - 1), (s - i0).astype(np.float32)


def _motion_at(motion: Motion, out_fps: float, n: int) -> Motion:
    """`motion` at n output frames of `out_fps`: positions and angles linear, the root quaternion by
    sign-aligned nlerp, keypoint positions linear (what both renderers read), keypoint rotations nearest."""
    i0, i1, w = _at_times(motion.num_frames, motion.fps, out_fps, n)
    w1 = w[:, None]  # (n, 1)

    def lerp(x: np.ndarray) -> np.ndarray:
        wx = w1.reshape((n,) + (1,) * (x.ndim - 1))
        return ((1 - wx) * x[i0] + wx * x[i1]).astype(np.float32)

    q0, q1 = motion.root_quat[i0], motion.root_quat[i1]  # (n, 4)
    q1 = np.where(np.sum(q0 * q1, axis=-1, keepdims=True) < 0, -q1, q1)
    quat = (1 - w1) * q0 + w1 * q1
    quat = (quat / np.linalg.norm(quat, axis=-1, keepdims=True)).astype(np.float32)
    near = np.where(w < 0.5, i0, i1)
    return Motion(
        float(out_fps),
        lerp(motion.root_pos),
        quat,
        lerp(motion.dof_pos),
        lerp(motion.keypoint_pos),
        motion.keypoint_quat[near],
        motion.text,
    )


def side_by_side(
    human, motion: Motion, out, *, fps: float | None = None, size: tuple[int, int] = (480, 480), backend: str = "auto"
) -> str:
    """An mp4 of the human source clip (left, stick figure) beside the G1 motion (right), on one clock.

    human: a `HumanClip`, joints (T_h, 22, 3) at `human.fps`; motion: (T_r frames) at `motion.fps`.
    fps: the video's (default the motion's). Both clips are sampled at the times k / fps, linearly
    between their own frames, for round(max(duration_h, duration_r) * fps) frames; the shorter holds
    its last frame (labelled "ended"). size: (width, height) of one panel, the video is 2 * width
    wide. Both cameras follow the root from the same angle; the human's aims at the same fraction
    of its height as the robot's. Each panel carries its name and the time, the caption runs along
    the bottom. Returns the robot renderer used ("mujoco" or "stick").
    """

    joints = np.asarray(human.joints, np.float32)
    if joints.ndim != 3 or joints.shape[1:] != (S.NUM_JOINTS, 3) or joints.shape[0] < 1:
        raise ValueError(f"human joints must be (T, {S.NUM_JOINTS}, 3) with T >= 1, got {joints.shape}")
    if not np.isfinite(joints).all():
        raise ValueError(f"the human clip has {int((~np.isfinite(joints)).sum())} non-finite joint values")
    fps = float(motion.fps if fps is None else fps)
    if not (fps > 0 and human.fps > 0):
        raise ValueError(f"frame rates must be positive, got video {fps}, human clip {human.fps}")
    w, h = size
    Th = joints.shape[0]
    n = max(1, round(max(Th / human.fps, motion.duration) * fps))
    robot, used = _robot_frames(_motion_at(motion, fps, n), w, h, backend)
    i0, i1, wt = _at_times(Th, human.fps, fps, n)
    wt = wt[:, None, None]  # (n, 1, 1)
    pose = (1 - wt) * joints[i0] + wt * joints[i1]  # (n, 22, 3)
    look_z = 0.75 / 1.3 * S.estimate_height(joints)  # as `before_after`: the robot's 0.75 m of its 1.3 m
    caption = (tuple(human.captions) or motion.text or ("",))[0]

    def frames():
        for k, right in enumerate(robot):
            t = k / fps
            left = draw_stick(pose[k], S.BONES, S.JOINT_NAMES, pose[k, 0], w, h, look_z=look_z)
            left = _label(left, f"human  {t:.2f} s" + ("  ended" if t >= Th / human.fps else ""))
            right = _label(right, f"G1  {t:.2f} s" + ("  ended" if t >= motion.duration else ""))
            frame = np.concatenate([left, right], axis=1)  # (H, 2W, 3)
            frame[:, w - 1 : w + 1] = 90  # the seam
            yield _label(frame, caption, bottom=True) if caption else frame

    _write_mp4(out, frames(), fps, (2 * w, h))
    return used


def before_after(
    human, motion: Motion, out, *, frames: int = 4, size: tuple[int, int] = (320, 360), backend: str = "auto"
) -> str:
    """A PNG: the human skeleton (top row) above the retargeted G1 (bottom row) at `frames` instants.

    human: a `HumanClip` at the motion's frame rate. Returns the robot renderer used.
    """
    import cv2

    w, h = size
    ts = np.linspace(0, motion.num_frames - 1, frames).round().astype(int)
    sub = Motion(
        motion.fps,
        motion.root_pos[ts],
        motion.root_quat[ts],
        motion.dof_pos[ts],
        motion.keypoint_pos[ts],
        motion.keypoint_quat[ts],
        motion.text,
    )
    robot, used = None, "stick"
    if backend in ("auto", "mujoco"):
        try:
            robot, used = list(_mujoco_frames(sub, w, h)), "mujoco"
        except Exception:
            if backend == "mujoco":
                raise
    if robot is None:
        robot = list(_stick_frames(sub, w, h))
    # the camera aims at the same fraction of body height as for the robot (0.75 m of a 1.3 m G1)
    look_z = 0.75 / 1.3 * S.estimate_height(human.joints)
    top = [
        draw_stick(
            human.joints[t], S.BONES, S.JOINT_NAMES, human.joints[t, 0], w, h, f"human {t / human.fps:.1f}s", look_z
        )
        for t in ts
    ]
    grid = np.concatenate([np.concatenate(top, axis=1), np.concatenate(robot, axis=1)], axis=0)
    atomic_write(out, lambda tmp: cv2.imwrite(tmp, np.ascontiguousarray(grid[..., ::-1])), suffix=".png")
    return used


SHEET_COLUMNS = 4
_TITLE_SCALE, _TITLE_LINE, _TITLE_PAD = 0.7, 28, 10  # caption font scale, line height and margin (px)


def _stills(motion: Motion, ts: np.ndarray, width: int, height: int, backend: str) -> tuple[list[np.ndarray], str]:
    """Unlabelled RGB stills (H, W, 3) of frames `ts`, by the same backend choice as `render_motion`."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown render backend {backend!r}; choose from {BACKENDS}")
    if backend in ("auto", "mujoco"):
        sub = Motion(
            motion.fps,
            motion.root_pos[ts],
            motion.root_quat[ts],
            motion.dof_pos[ts],
            motion.keypoint_pos[ts],
            motion.keypoint_quat[ts],
            motion.text,
        )
        try:
            return [np.array(f) for f in _mujoco_frames(sub, width, height)], "mujoco"
        except Exception as e:  # no GL context: EGL/OSMesa missing, no display
            if backend == "mujoco":
                raise RuntimeError(
                    f"MuJoCo offscreen rendering is unavailable ({type(e).__name__}: {e}); "
                    "set MUJOCO_GL=egl or osmesa, or use --backend stick"
                ) from e

    stills = [draw_stick(motion.keypoint_pos[t], BONES, KEYPOINT_NAMES, motion.root_pos[t], width, height) for t in ts]
    return stills, "stick"


def _label(img: np.ndarray, text: str, bottom: bool = False) -> np.ndarray:
    """White text on a dark box at the top (or bottom) left: readable on MuJoCo's sky and the stick
    figure's grey. Text wider than the image is cut at a word."""
    import cv2

    img = np.ascontiguousarray(img)
    words = text.split(" ")
    while (
        len(words) > 1 and cv2.getTextSize(" ".join(words), cv2.FONT_HERSHEY_SIMPLEX, 0.55, 1)[0][0] > img.shape[1] - 16
    ):
        words = words[:-1]
    text = " ".join(words)
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.55, 1)
    y0 = img.shape[0] - 12 - th - base if bottom else 4
    cv2.rectangle(img, (4, y0), (12 + tw, y0 + 8 + th + base), (40, 40, 40), -1)
    cv2.putText(img, text, (8, y0 + 4 + th), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def _wrap(text: str, width: int) -> list[str]:
    """Greedy word wrap of `text` to lines that fit `width` pixels in the title font."""
    import cv2

    lines: list[str] = []
    for word in text.split():
        cand = f"{lines[-1]} {word}" if lines else word
        fits = cv2.getTextSize(cand, cv2.FONT_HERSHEY_SIMPLEX, _TITLE_SCALE, 1)[0][0] <= width - 2 * _TITLE_PAD
        if lines and fits:
            lines[-1] = cand
        else:
            lines.append(word)
    return lines


def contact_sheet(
    motion: Motion,
    out,
    *,
    frames: int = 8,
    size: tuple[int, int] = (320, 240),
    backend: str = "auto",
    columns: int = SHEET_COLUMNS,
    title: str | None = None,
) -> str:
    """A PNG grid of `frames` stills evenly spaced over the clip (first and last frame included),
    `columns` a row, each labelled with its time, under `title` (default the caption,
    `motion.text[0]`, when the motion has one). size: (width, height) of one still. A clip shorter
    than `frames` gives one still per frame. Returns the renderer used ("mujoco" or "stick")."""
    import cv2

    if frames < 1:
        raise ValueError(f"a contact sheet needs at least one frame, got frames={frames}")
    w, h = size
    n = min(int(frames), motion.num_frames)
    ts = np.linspace(0, motion.num_frames - 1, n).round().astype(int)
    stills, used = _stills(motion, ts, w, h, backend)
    tiles = [_label(img, f"{t / motion.fps:.2f} s  (frame {t})") for img, t in zip(stills, ts)]
    cols = min(n, max(1, int(columns)))
    rows = -(-n // cols)
    tiles += [np.full((h, w, 3), 255, np.uint8)] * (rows * cols - n)
    grid = np.concatenate([np.concatenate(tiles[r * cols : (r + 1) * cols], axis=1) for r in range(rows)], axis=0)
    title = title if title is not None else (motion.text[0] if motion.text else "")
    if title:
        lines = _wrap(title, grid.shape[1])
        band = np.full((len(lines) * _TITLE_LINE + _TITLE_PAD, grid.shape[1], 3), 255, np.uint8)
        for i, line in enumerate(lines):
            cv2.putText(
                band,
                line,
                (_TITLE_PAD, (i + 1) * _TITLE_LINE - 4),
                cv2.FONT_HERSHEY_SIMPLEX,
                _TITLE_SCALE,
                (20, 20, 20),
                1,
                cv2.LINE_AA,
            )
        grid = np.concatenate([band, grid], axis=0)

    def write(tmp: str) -> None:
        if not cv2.imwrite(tmp, np.ascontiguousarray(grid[..., ::-1])):  # RGB -> BGR
            raise RuntimeError(f"opencv could not write a PNG for {out}")

    atomic_write(out, write, suffix=".png")
    return used
