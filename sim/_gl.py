"""Choose MuJoCo's headless OpenGL backend before ``mujoco`` is first imported.

MuJoCo reads ``MUJOCO_GL`` at import time. The twin renders offscreen on the CPU, so it
defaults to EGL (Mesa's llvmpipe through libEGL), which renders without a display and is the
faster of the two here; ``MUJOCO_GL=osmesa`` selects OSMesa instead. A value the user has set
is never overridden.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] == "osmesa":
    # PyOpenGL must use the same platform as MuJoCo's context.
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
elif os.environ["MUJOCO_GL"] == "egl":
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
