"""minihil: a small, readable reference implementation of HIL-SERL.

Luo, Xu, Wu, Levine (2024), "Precise and Dexterous Robotic Manipulation via
Human-in-the-Loop Reinforcement Learning". The files follow the paper; see README.md for the map.

Importing the package is cheap: submodules (``minihil.nn``, ``minihil.env``, ...) are imported
only when asked for, and nothing here needs a compiler or a display.
"""
import os

__version__ = "0.1.0"

# Everything must run headless. MuJoCo picks its OpenGL backend when it is first imported, so
# choose software EGL here, before any submodule imports mujoco, unless the user chose already or
# a display is present.
if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
