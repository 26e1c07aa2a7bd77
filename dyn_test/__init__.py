"""Transfer test of the learned multi-goal IK policy under full rigid-body dynamics (MuJoCo,
dm-control): scene from the robot's URDF, velocity-level controller, dynamic metrics, the
`python -m dyn_test.transfer` CLI, snapshots and video.

On a headless machine an OpenGL backend for offscreen rendering is chosen here, before MuJoCo
or dm_control read `MUJOCO_GL`: EGL or OSMesa when their libraries are installed, else none
(rendering then falls back to a matplotlib drawing; nothing fails for want of a renderer).
"""

from __future__ import annotations

import ctypes.util
import os


def _choose_gl_backend() -> None:
    if os.environ.get("MUJOCO_GL") or os.environ.get("DISPLAY"):
        return
    for backend, library in (("egl", "EGL"), ("osmesa", "OSMesa")):
        if not ctypes.util.find_library(library):
            continue
        os.environ["PYOPENGL_PLATFORM"] = backend
        try:  # dm_control imports its PyOpenGL backend eagerly: make sure that works
            __import__(f"OpenGL.{library}")
        except Exception:
            del os.environ["PYOPENGL_PLATFORM"]
            continue
        os.environ["MUJOCO_GL"] = backend
        return
    os.environ["MUJOCO_GL"] = "disable"


_choose_gl_backend()
