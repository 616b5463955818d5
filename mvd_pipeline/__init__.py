"""mvd-pipeline: a LeRobot-native, dataset-first pipeline for Multi-View Dreaming."""

import os as _os

# MuJoCo picks its GL backend at import time; headless machines need EGL. Set it before anything
# imports mujoco (dm_control, robosuite). A user's explicit choice (e.g. osmesa) wins.
_os.environ.setdefault("MUJOCO_GL", "egl")
_os.environ.setdefault("PYOPENGL_PLATFORM", _os.environ["MUJOCO_GL"])

__version__ = "0.1.0"
