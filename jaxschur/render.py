"""Render a robot-motion file to mp4: MuJoCo's offscreen renderer, or an opencv stick figure.

The MuJoCo route draws Menagerie's `scene.xml` (the G1 meshes on a floor) with a camera that follows
the pelvis; it needs an OpenGL context (`MUJOCO_GL=egl` through Mesa, or `osmesa`). Where none can be
made, the stick-figure route projects the 17 virtual keypoints with a pinhole camera and draws them
with opencv, so a video always comes out. Frames are written by opencv's `mp4v` writer to a temporary
file that replaces the target only when complete.
"""

from __future__ import annotations

import os

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")  # read by mujoco at import; headless machines have no glfw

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
    cam.distance, cam.azimuth, cam.elevation = 3.2, 150.0, -15.0
    qpos = motion.qpos

    def frames():
        try:
            for q in qpos:
                data.qpos[:] = q
                mujoco.mj_kinematics(model, data)
                cam.lookat[:] = [q[0], q[1], 0.75]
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


def _stick_frames(motion: Motion, width: int, height: int):
    import cv2

    az = np.radians(150.0)
    offset = 3.2 * np.array([np.cos(az), np.sin(az), 0.0]) * np.cos(np.radians(15)) + [0, 0, 3.2 * np.sin(np.radians(15))]
    grid = np.arange(-3.0, 3.01, 0.5)
    caption = motion.text[0] if motion.text else ""
    for t in range(motion.num_frames):
        root = motion.root_pos[t]
        target = np.array([root[0], root[1], 0.75])
        eye = target + offset
        img = np.full((height, width, 3), 235, np.uint8)
        cx, cy = np.round(root[0] * 2) / 2, np.round(root[1] * 2) / 2
        for g in grid:  # floor grid around the robot
            for a, b in (([cx + g, cy - 3, 0], [cx + g, cy + 3, 0]), ([cx - 3, cy + g, 0], [cx + 3, cy + g, 0])):
                p = _project(np.array([a, b], float), eye, target, width, height)
                cv2.line(img, tuple(int(v) for v in p[0]), tuple(int(v) for v in p[1]), (205, 205, 205), 1, cv2.LINE_AA)
        px = _project(motion.keypoint_pos[t].astype(float), eye, target, width, height)
        for i, j in BONES:
            left = "left" in _name(j)
            color = (40, 90, 200) if left else (200, 80, 40) if "right" in _name(j) else (60, 60, 60)
            cv2.line(img, tuple(int(v) for v in px[i]), tuple(int(v) for v in px[j]), color, 4, cv2.LINE_AA)
        for p in px:
            cv2.circle(img, (int(p[0]), int(p[1])), 5, (30, 30, 30), -1, cv2.LINE_AA)
        label = f"{t / motion.fps:5.2f}s  {caption}"[:80]
        cv2.putText(img, label, (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (20, 20, 20), 1, cv2.LINE_AA)
        yield img


def _name(i: int) -> str:
    from jaxschur.robot.keypoints import KEYPOINT_NAMES

    return KEYPOINT_NAMES[i]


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
