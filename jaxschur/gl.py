"""Choose MuJoCo's OpenGL backend before the first `import mujoco` (which reads MUJOCO_GL once).

Headless machines have no display for GLFW, so we prefer EGL (Mesa on CPU machines, the NVIDIA
driver on GPU hosts). But with MUJOCO_GL=egl, `import mujoco` itself fails where no libEGL can be
loaded (seen on a GPU image), which would break every command, rendering or not. So EGL is chosen
only when its library is found; otherwise MUJOCO_GL stays unset, mujoco imports, and rendering
falls back to the stick figure. A user's own MUJOCO_GL always wins.
"""

from __future__ import annotations

import ctypes.util
import os


def configure_mujoco_gl() -> str | None:
    if "MUJOCO_GL" not in os.environ and ctypes.util.find_library("EGL"):
        os.environ["MUJOCO_GL"] = "egl"
    return os.environ.get("MUJOCO_GL")
