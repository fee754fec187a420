"""Digital twin: a MuJoCo cholecystectomy scene with simulated PSMs, endoscope and ESU.

Entry point: :func:`sim.backend.create`. See ``docs/sim.md``.

Importing the package chooses MuJoCo's headless OpenGL backend (``sim._gl``) before any
submodule imports ``mujoco``; it must stay the first statement here.
"""

from sim import _gl  # noqa: F401
