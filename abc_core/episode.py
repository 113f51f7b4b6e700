"""The `Episode` every reader yields: 14-D state and action on the 30 Hz clock, frames per camera role; the
one place that names an episode's folder (`episode_<id>`, in every format and in the training cache); and the
rule every identifier that becomes a path part or a key obeys."""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import numpy as np

from abc_core import layout

FOLDER_PREFIX = "episode_"
FOLDER_GLOB = FOLDER_PREFIX + "*"  #: matches every episode folder in a dataset's (or task's) folder

#: an id that becomes a path part or a key (dataset, episode, run, ...): a letter or digit, then letters, digits,
#: ".", "_" or "-", 128 characters at most. So no "/", "\\", "..", leading dot, space or control character ever
#: reaches a path. Free text (task names, prompts, operator notes) is stored as data and never becomes a path.
ID_RULE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
ID_RULE_TEXT = "a letter or digit, then letters, digits, '.', '_' or '-' (at most 128)"


class IdentifierError(ValueError):
    """An id outside `ID_RULE`; the message shows the value escaped."""

    def __init__(self, kind: str, value: object):
        self.kind, self.value = kind, value
        super().__init__(f"{kind} {ascii(value)}: expected {ID_RULE_TEXT}")


def check_id(kind: str, value: object) -> str:
    """`value` if it obeys the identifier rule, else `IdentifierError` naming `kind` ("dataset", "episode id")."""
    if not isinstance(value, str) or not ID_RULE.fullmatch(value):
        raise IdentifierError(kind, value)
    return value


def episode_name(episode_id: str) -> str:
    """The name of an episode's folder, and how errors name the episode."""
    return f"{FOLDER_PREFIX}{episode_id}"


def episode_folder(parent: str | Path, episode_id: str) -> Path:
    return Path(parent) / episode_name(check_id("episode id", episode_id))


def is_episode_folder(name: str) -> bool:
    return name.startswith(FOLDER_PREFIX)


def episode_id_of(name: str) -> str:
    """The episode id in a folder's (or file's) name: "episode_0042" -> "0042"; a name without the prefix is
    the id itself."""
    return name.removeprefix(FOLDER_PREFIX)


class EpisodeError(Exception):
    """Bad input for one episode. The message names the episode, what was expected, and the file."""

    def __init__(self, episode: str, message: str, path: object = None):
        self.episode = episode
        self.reason = message
        self.path = None if path is None else str(path)
        super().__init__(f"{episode}: {message}" + (f" [{self.path}]" if self.path else ""))


@dataclass(frozen=True)
class Subtask:
    start_step: int
    end_step: int  # exclusive
    label: str


Frames = dict[str, np.ndarray]  # camera role -> (H, W, 3) uint8 RGB


@dataclass
class Episode:
    episode_id: str
    task: str
    prompt: str
    states: np.ndarray  # (T, 14) float64
    actions: np.ndarray  # (T, 14) float64
    #: Re-iterable source of frames: each call yields one `Frames` per step, T in all, decoded lazily so that
    #: a long episode never sits in memory whole.
    frames: Callable[[], Iterator[Frames]]
    camera_resolutions: dict[str, tuple[int, int]]  # role -> (width, height) of the source camera
    source_uri: str
    source_format: str
    operator_id: str | None = None
    collected_at: datetime | None = None
    subtasks: list[Subtask] = field(default_factory=list)
    t0_ns: int = 0
    extra: dict = field(default_factory=dict)
    #: (T, E) float64 or None: privileged per-step world state (in simulation, the objects' poses), as LeRobot's
    #: `observation.environment_state`; a policy never sees it, training may regress it as an auxiliary target
    environment_state: np.ndarray | None = None

    @property
    def num_steps(self) -> int:
        return int(self.states.shape[0])

    @property
    def duration_s(self) -> float:
        return self.num_steps / layout.FPS

    @property
    def name(self) -> str:
        return episode_name(self.episode_id)

    def validate(self) -> Episode:
        """Raise `EpisodeError` unless the id obeys the identifier rule and states, actions, cameras and subtasks
        fit the ABC layout."""
        path = self.source_uri
        try:
            check_id("episode id", self.episode_id)
        except IdentifierError as e:  # named escaped: the id itself must not reach a path, a log or a terminal
            raise EpisodeError(f"{FOLDER_PREFIX}{ascii(self.episode_id)}", str(e), path) from None
        for what, arr in (("state", self.states), ("action", self.actions)):
            if arr.ndim != 2 or arr.shape[1] != layout.DIM:
                raise EpisodeError(self.name, f"{what} has shape {arr.shape}, expected (T, {layout.DIM})", path)
            bad = ~np.isfinite(arr)
            if bad.any():
                row, col = map(int, np.argwhere(bad)[0])
                raise EpisodeError(
                    self.name,
                    f"{int(bad.sum())} non-finite {what} values, first at step {row} "
                    f"({layout.JOINT_NAMES[col]})",
                    path,
                )
        if self.states.shape[0] != self.actions.shape[0]:
            raise EpisodeError(self.name, f"{self.states.shape[0]} state rows, {self.actions.shape[0]} action rows",
                               path)
        env = self.environment_state
        if env is not None and (env.ndim != 2 or env.shape[0] != self.num_steps):
            raise EpisodeError(self.name, f"environment state of shape {env.shape}, expected ({self.num_steps}, E)",
                               path)
        if env is not None and not np.isfinite(env).all():
            raise EpisodeError(self.name, f"{int((~np.isfinite(env)).sum())} non-finite environment state values",
                               path)
        if self.num_steps == 0:
            raise EpisodeError(self.name, "no steps on the 30 Hz clock", path)
        missing = [r for r in layout.CAMERA_ROLES if r not in self.camera_resolutions]
        if missing:
            raise EpisodeError(self.name, f"missing camera role(s) {missing}, expected {list(layout.CAMERA_ROLES)}",
                               path)
        for s in self.subtasks:
            if not (0 <= s.start_step < s.end_step <= self.num_steps):
                raise EpisodeError(
                    self.name, f"subtask {s.label!r} spans steps [{s.start_step}, {s.end_step}), "
                    f"outside [0, {self.num_steps})", path)
        return self


def subtasks_from_times(
    spans: list[tuple[int, int, str]], t0_ns: int, num_steps: int
) -> list[Subtask]:
    """Turn (start_ns, end_ns, label) spans into step ranges on the clock whose step 0 is at `t0_ns`."""
    out = []
    for start_ns, end_ns, label in spans:
        start = max(0, math.ceil((start_ns - t0_ns) / layout.TICK_NS))
        end = min(num_steps, math.floor((end_ns - t0_ns) / layout.TICK_NS) + 1)
        if start < end:
            out.append(Subtask(start, end, label))
    return out
