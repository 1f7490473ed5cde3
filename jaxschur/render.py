"""Render a robot-motion file to mp4 or a contact sheet: MuJoCo's offscreen renderer, or an opencv stick figure.

The MuJoCo route draws Menagerie's `scene.xml` (the G1 meshes on a floor) with a camera that follows
the pelvis; it needs an OpenGL context (`MUJOCO_GL=egl` through Mesa, or `osmesa`). Where none can be
made, the stick-figure route projects the 17 virtual keypoints with a pinhole camera and draws them
with opencv, so a video always comes out. Frames are written by opencv's `mp4v` writer to a temporary
file that replaces the target only when complete. `contact_sheet` is one PNG of N stills evenly
spaced over the clip (a grid of at most `SHEET_COLUMNS` a row), each labelled with its time, under
the clip's caption as a title; it is written atomically too.
"""

from __future__ import annotations


import numpy as np

from jaxschur.gl import configure_mujoco_gl  # noqa: E402

configure_mujoco_gl()  # before the first `import mujoco`

from jaxschur.core.io import atomic_write  # noqa: E402
from jaxschur.robot.keypoints import BONES  # noqa: E402
from jaxschur.robot.motion import Motion  # noqa: E402

BACKENDS = ("auto", "mujoco", "stick")


def _mujoco_frames(motion: Motion, width: int, height: int):
    import mujoco

    from jaxschur.robot import g1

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


def draw_stick(points: np.ndarray, bones, names, root: np.ndarray, width: int, height: int, label: str = "",
               look_z: float = 0.75) -> np.ndarray:  # fmt: skip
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
    from jaxschur.robot.keypoints import KEYPOINT_NAMES

    caption = motion.text[0] if motion.text else ""
    for t in range(motion.num_frames):
        yield draw_stick(motion.keypoint_pos[t], BONES, KEYPOINT_NAMES, motion.root_pos[t], width, height,
                         f"{t / motion.fps:5.2f}s  {caption}")  # fmt: skip


def render_motion(motion: Motion, out, *, width: int = 640, height: int = 480, backend: str = "auto") -> str:
    """Write `motion` as an mp4 at its own fps. Returns the backend used ("mujoco" or "stick")."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown render backend {backend!r}; choose from {BACKENDS}")
    frames, used = None, "stick"
    if backend in ("auto", "mujoco"):
        try:
            frames, used = _mujoco_frames(motion, width, height), "mujoco"
        except Exception as e:  # no GL context: EGL/OSMesa missing, no display
            if backend == "mujoco":
                raise RuntimeError(f"MuJoCo offscreen rendering is unavailable ({type(e).__name__}: {e}); "
                                   "set MUJOCO_GL=egl or osmesa, or use --backend stick") from e  # fmt: skip
    if frames is None:
        frames = _stick_frames(motion, width, height)
    def write(tmp: str) -> None:
        import cv2

        writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), float(motion.fps), (width, height))
        if not writer.isOpened():
            raise RuntimeError("opencv could not open an mp4 writer (mp4v); is opencv built with video I/O?")
        try:
            for rgb in frames:
                writer.write(np.ascontiguousarray(rgb[..., ::-1]))  # RGB -> BGR
        finally:
            writer.release()

    atomic_write(out, write, suffix=".mp4")
    return used


def before_after(human, motion: Motion, out, *, frames: int = 4, size: tuple[int, int] = (320, 360), backend: str = "auto") -> str:
    """A PNG: the human skeleton (top row) above the retargeted G1 (bottom row) at `frames` instants.

    human: a `HumanClip` at the motion's frame rate. Returns the robot renderer used.
    """
    import cv2

    from jaxschur.human import skeleton as S

    w, h = size
    ts = np.linspace(0, motion.num_frames - 1, frames).round().astype(int)
    sub = Motion(motion.fps, motion.root_pos[ts], motion.root_quat[ts], motion.dof_pos[ts],
                 motion.keypoint_pos[ts], motion.keypoint_quat[ts], motion.text)  # fmt: skip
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
    top = [draw_stick(human.joints[t], S.BONES, S.JOINT_NAMES, human.joints[t, 0], w, h, f"human {t / human.fps:.1f}s", look_z)
           for t in ts]  # fmt: skip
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
        sub = Motion(motion.fps, motion.root_pos[ts], motion.root_quat[ts], motion.dof_pos[ts],
                     motion.keypoint_pos[ts], motion.keypoint_quat[ts], motion.text)  # fmt: skip
        try:
            return [np.array(f) for f in _mujoco_frames(sub, width, height)], "mujoco"
        except Exception as e:  # no GL context: EGL/OSMesa missing, no display
            if backend == "mujoco":
                raise RuntimeError(f"MuJoCo offscreen rendering is unavailable ({type(e).__name__}: {e}); "
                                   "set MUJOCO_GL=egl or osmesa, or use --backend stick") from e  # fmt: skip
    from jaxschur.robot.keypoints import KEYPOINT_NAMES

    stills = [draw_stick(motion.keypoint_pos[t], BONES, KEYPOINT_NAMES, motion.root_pos[t], width, height) for t in ts]
    return stills, "stick"


def _label(img: np.ndarray, text: str) -> np.ndarray:
    """White text on a dark box at the top left: readable on MuJoCo's sky and the stick figure's grey."""
    import cv2

    img = np.ascontiguousarray(img)
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.55, 1)
    cv2.rectangle(img, (4, 4), (12 + tw, 12 + th + base), (40, 40, 40), -1)
    cv2.putText(img, text, (8, 8 + th), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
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


def contact_sheet(motion: Motion, out, *, frames: int = 8, size: tuple[int, int] = (320, 240),
                  backend: str = "auto") -> str:  # fmt: skip
    """A PNG grid of `frames` stills evenly spaced over the clip (first and last frame included),
    `SHEET_COLUMNS` a row, each labelled with its time, under the caption (`motion.text[0]`) as a
    title when the motion has one. size: (width, height) of one still. A clip shorter than `frames`
    gives one still per frame. Returns the renderer used ("mujoco" or "stick")."""
    import cv2

    if frames < 1:
        raise ValueError(f"a contact sheet needs at least one frame, got frames={frames}")
    w, h = size
    n = min(int(frames), motion.num_frames)
    ts = np.linspace(0, motion.num_frames - 1, n).round().astype(int)
    stills, used = _stills(motion, ts, w, h, backend)
    tiles = [_label(img, f"{t / motion.fps:.2f} s  (frame {t})") for img, t in zip(stills, ts)]
    cols = min(n, SHEET_COLUMNS)
    rows = -(-n // cols)
    tiles += [np.full((h, w, 3), 255, np.uint8)] * (rows * cols - n)
    grid = np.concatenate([np.concatenate(tiles[r * cols : (r + 1) * cols], axis=1) for r in range(rows)], axis=0)
    if motion.text:
        lines = _wrap(motion.text[0], grid.shape[1])
        band = np.full((len(lines) * _TITLE_LINE + _TITLE_PAD, grid.shape[1], 3), 255, np.uint8)
        for i, line in enumerate(lines):
            cv2.putText(band, line, (_TITLE_PAD, (i + 1) * _TITLE_LINE - 4), cv2.FONT_HERSHEY_SIMPLEX, _TITLE_SCALE,
                        (20, 20, 20), 1, cv2.LINE_AA)  # fmt: skip
        grid = np.concatenate([band, grid], axis=0)

    def write(tmp: str) -> None:
        if not cv2.imwrite(tmp, np.ascontiguousarray(grid[..., ::-1])):  # RGB -> BGR
            raise RuntimeError(f"opencv could not write a PNG for {out}")

    atomic_write(out, write, suffix=".png")
    return used
