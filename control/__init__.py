"""The headless control process: robot model, simulation, devices, control, recording."""

import os

# Offscreen rendering without a display: EGL (Mesa llvmpipe on CPU machines). MuJoCo reads
# this when it is first imported, so it is set before any control module imports mujoco.
os.environ.setdefault("MUJOCO_GL", "egl")
