"""Small motions for tests, built from closed-form joint trajectories."""

import numpy as np

from jaxschur.robot import constants as C


def spinning_qpos(T: int, turns: float = 1.5) -> np.ndarray:
    """(T, 36): the robot walks a circle-ish path, turning `turns` revolutions, waving its arms."""
    t = np.linspace(0.0, 1.0, T)
    q = np.tile(C.stand_qpos().astype(np.float64), (T, 1))
    yaw = 2 * np.pi * turns * t
    q[:, 0] = 0.5 * np.cos(yaw)
    q[:, 1] = 0.5 * np.sin(yaw)
    q[:, 3] = np.cos(yaw / 2)
    q[:, 6] = np.sin(yaw / 2)
    ls = 7 + C.JOINT_NAMES.index("left_shoulder_pitch_joint")
    lk = 7 + C.JOINT_NAMES.index("left_knee_joint")
    q[:, ls] = -1.0 * np.sin(6 * np.pi * t)
    q[:, lk] = 0.6 * (1 - np.cos(4 * np.pi * t))
    return q.astype(np.float32)


def video_frames(path) -> list[np.ndarray]:
    """Every frame of a video file as float32 (H, W, 3) BGR arrays, read with OpenCV."""
    import cv2

    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            return frames
        frames.append(f.astype(np.float32))
