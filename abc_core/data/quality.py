"""Quality checks of one cache episode: what a curator filters a large corpus on. Frozen or dropped camera
frames (a camera's image repeating while the arms move: a dropped frame is filled by repeating the last one),
joint states outside the arms' limits, joint-velocity spikes, the grippers' range, and the idle share of the
episode. Each is a number; `flags` says which cross their thresholds."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import cache

import numpy as np

from abc_core import layout
from abc_core.data.idle import active_window, runs
from abc_core.episode import EpisodeError
from abc_core.video.cache import CacheEpisode


@dataclass(frozen=True)
class Thresholds:
    #: a camera's frame repeats the last one it showed that was not a repeat where its mean absolute grey-level change
    #: (0-255) is below `same_frame` and fewer than `same_frame_share` of its pixels changed by more than
    #: `changed_level`. A wrist camera turning over the table changes every pixel a little; the fixed top camera's view
    #: of a moving arm changes few pixels, by much (the mean alone called 92 % of the bottles demonstrations' top
    #: cameras frozen)
    same_frame: float = 0.5
    same_frame_share: float = 0.001
    changed_level: int = 8
    #: an arm joint moving more than this (rad) during a repeat makes it a frozen camera, not a still scene
    moved_rad: float = 0.02
    frozen_steps: int = 5  #: a repeat this long (steps) while moving is flagged
    limit_margin_rad: float = 0.05  #: beyond a joint limit by more than this is out of range
    spike_rad_s: float = 8.0  #: an arm joint faster than this (|Δq| · 30 Hz) is a spike
    gripper_margin: float = 0.05  #: a gripper outside [-margin, 1 + margin] is out of its range
    idle_fraction: float = 0.5  #: more idle than this share of the episode is flagged


@dataclass(frozen=True)
class Quality:
    frozen_steps: int  #: the longest repeat of a camera's frame while an arm moved
    frozen_camera: str | None
    out_of_range: int  #: state values beyond the joint limits
    max_joint_speed: float  #: rad/s, the fastest arm joint step
    speed_spikes: int  #: steps with an arm joint faster than the spike threshold
    gripper_min: float
    gripper_max: float
    idle_fraction: float  #: the share of steps outside the active window (idle head and tail)
    flags: tuple[str, ...]

    def to_row(self) -> dict:
        return asdict(self) | {"flags": list(self.flags)}


@cache
def joint_limits() -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) of the 14-D state: the YAM arm joints' ranges in the station model, the grippers [0, 1]."""
    from abc_core.sim.station import SIDES, Station

    model = Station().model
    lo, hi = np.zeros(layout.DIM), np.ones(layout.DIM)
    arms = [*range(layout.LEFT_ARM.start, layout.LEFT_ARM.stop), *range(layout.RIGHT_ARM.start, layout.RIGHT_ARM.stop)]
    names = [f"{s}_joint{i + 1}" for s in SIDES for i in range(6)]
    for index, name in zip(arms, names, strict=True):
        lo[index], hi[index] = model.joint(name).range
    return lo, hi


def repeated_frames(episode: CacheEpisode, thresholds: Thresholds = Thresholds()) -> np.ndarray:
    """(T, cameras) bool: whether each camera's frame repeats the last one it showed that was not a repeat (step
    0: False). Against that frame, a camera moving slowly adds its changes up; a frozen one shows none."""
    cameras = len(layout.CAMERA_ROLES)  # stacked top to bottom, each square
    rows, shown = [], None
    for frame in episode.frames("gray"):
        grey = frame.astype(np.int16).reshape(cameras, frame.shape[0] // cameras, frame.shape[1])
        if shown is None:
            rows.append(np.zeros(cameras, bool))
            shown = grey
            continue
        change = np.abs(grey - shown)
        changed = (change > thresholds.changed_level).mean(axis=(1, 2))
        rows.append((change.mean(axis=(1, 2)) < thresholds.same_frame) & (changed < thresholds.same_frame_share))
        shown = np.where(rows[-1][:, None, None], shown, grey)
    return np.array(rows, bool).reshape(-1, cameras)


#: the arm joints whose motion a camera must show: a wrist camera its own arm's, the top camera either arm's
WATCHED = {"top": np.r_[np.arange(0, 6), np.arange(7, 13)], "left": np.arange(0, 6), "right": np.arange(7, 13)}


def frozen_runs(repeated: np.ndarray, states: np.ndarray, thresholds: Thresholds) -> tuple[int, str | None]:
    """The longest run of repeated frames of one camera during which a joint it watches (`WATCHED`) moved by
    more than `moved_rad`, and that camera."""
    best, camera = 0, None
    for c, role in enumerate(layout.CAMERA_ROLES):
        arms = states[:, WATCHED[role]]
        for t, end in runs(repeated[:, c], True):  # step 0 never repeats, so each run repeats frame t - 1
            moved = np.abs(arms[t - 1:end] - arms[t - 1]).max()
            if moved > thresholds.moved_rad and end - t > best:
                best, camera = end - t, role
    return best, camera


def check_episode(episode: CacheEpisode, thresholds: Thresholds = Thresholds()) -> Quality:
    data = episode.states_actions()
    states, actions = data[:, : layout.DIM], data[:, layout.DIM:]
    repeated = repeated_frames(episode, thresholds)
    if len(repeated) != len(states):
        raise EpisodeError(episode.name, f"{len(repeated)} frames decoded, {len(states)} state rows",
                           episode.video_uri)
    frozen, camera = frozen_runs(repeated, states, thresholds)
    lo, hi = joint_limits()
    arm = np.ones(layout.DIM, bool)
    arm[list(layout.GRIPPER_INDICES)] = False
    beyond = (states[:, arm] < lo[arm] - thresholds.limit_margin_rad) | (states[:, arm] > hi[arm] +
                                                                          thresholds.limit_margin_rad)
    speed = np.abs(np.diff(states[:, arm], axis=0)) * layout.FPS if len(states) > 1 else np.zeros((0, arm.sum()))
    fastest = speed.max(axis=1) if len(speed) else np.zeros(0)
    grippers = states[:, list(layout.GRIPPER_INDICES)]
    start, stop = active_window(actions)
    idle = 1.0 - (stop - start) / len(states)
    quality = dict(frozen_steps=int(frozen), frozen_camera=camera, out_of_range=int(beyond.sum()),
                   max_joint_speed=float(fastest.max()) if len(fastest) else 0.0,
                   speed_spikes=int((fastest > thresholds.spike_rad_s).sum()),
                   gripper_min=float(grippers.min()), gripper_max=float(grippers.max()), idle_fraction=float(idle))
    flags = [name for name, bad in (
        ("frozen camera", frozen >= thresholds.frozen_steps),
        ("out of range", quality["out_of_range"] > 0),
        ("velocity spike", quality["speed_spikes"] > 0),
        ("gripper range", quality["gripper_min"] < -thresholds.gripper_margin
         or quality["gripper_max"] > 1 + thresholds.gripper_margin),
        ("idle", idle > thresholds.idle_fraction)) if bad]
    return Quality(**quality, flags=tuple(flags))
