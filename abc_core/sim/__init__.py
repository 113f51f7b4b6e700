"""ABC-Sim: the bimanual YAM station in MuJoCo, its tasks and their rubrics."""

import ctypes.util
import os

#: Where each use of the simulator takes its seeds (a seed fixes a task's placement). The ranges do not overlap, so
#: no evaluation trial replays a placement a policy was trained on: expert demonstrations from DEMO_SEED,
#: evaluation trials (sim-eval, the sweep, a DAgger round's before and after, the benchmarks) from EVAL_SEED,
#: DAgger rollouts from DAGGER_SEED, a block of DAGGER_BLOCK seeds per round; deployments on the simulated station
#: (`abc robot run`, then `abc real-eval run` and `abc robot dagger` each STATION_BLOCK further) from STATION_SEED,
#: beyond the first 980 rounds' blocks; placement renders for a vision stage (first frames only) from PLACEMENT_SEED,
#: far beyond the station's blocks.
DEMO_SEED, EVAL_SEED, DAGGER_SEED, DAGGER_BLOCK = 0, 10_000, 20_000, 1000
STATION_SEED, STATION_BLOCK = 1_000_000, 100_000
PLACEMENT_SEED = 500_000_000


def offscreen_backend() -> str:
    """EGL where its library is installed, else OSMesa (both render on the CPU without a display)."""
    if ctypes.util.find_library("EGL") or not ctypes.util.find_library("OSMesa"):
        return "egl"
    return "osmesa"


# MuJoCo reads MUJOCO_GL when it is first imported, so it is chosen before any sim module imports mujoco;
# a value already set (e.g. MUJOCO_GL=osmesa) wins.
os.environ.setdefault("MUJOCO_GL", offscreen_backend())
