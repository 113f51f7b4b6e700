"""ABC-Sim: the bimanual YAM station in MuJoCo, its tasks and their rubrics."""

import ctypes.util
import os


def offscreen_backend() -> str:
    """EGL where its library is installed, else OSMesa (both render on the CPU without a display)."""
    if ctypes.util.find_library("EGL") or not ctypes.util.find_library("OSMesa"):
        return "egl"
    return "osmesa"


# MuJoCo reads MUJOCO_GL when it is first imported, so it is chosen before any sim module imports mujoco;
# a value already set (e.g. MUJOCO_GL=osmesa) wins.
os.environ.setdefault("MUJOCO_GL", offscreen_backend())
