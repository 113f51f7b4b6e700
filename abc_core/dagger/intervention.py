"""Who is in control: the policy, or a teleoperator after a button or foot-pedal press. Handing back to the
policy passes the last executed intervention actions on as the RTC prefix of its next chunk, so the policy
continues from where the human left off instead of jumping."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np


class Mode(StrEnum):
    POLICY = "policy"
    TELEOP = "teleop"


@dataclass
class Transition:
    step: int
    to: Mode
    prefix: np.ndarray | None = None  # (d, 14) on handing back: the actions the policy must continue from


@dataclass
class InterventionStateMachine:
    prefix: int = 1  #: how many of the last intervention actions become the policy's RTC prefix
    mode: Mode = Mode.POLICY
    transitions: list[Transition] = field(default_factory=list)

    def __post_init__(self):
        self._recent: deque[np.ndarray] = deque(maxlen=max(1, self.prefix))
        self._step = 0

    def press(self) -> Transition:
        """The button / pedal: toggles between policy and teleop."""
        if self.mode is Mode.POLICY:
            self.mode = Mode.TELEOP
            self._recent.clear()
            t = Transition(self._step, Mode.TELEOP)
        else:
            self.mode = Mode.POLICY
            prefix = np.stack(self._recent)[-self.prefix:] if self._recent and self.prefix else None
            t = Transition(self._step, Mode.POLICY, prefix)
        self.transitions.append(t)
        return t

    def executed(self, action14: np.ndarray) -> bool:
        """Record one executed step; returns whether a teleoperator was in control of it."""
        teleop = self.mode is Mode.TELEOP
        if teleop:
            self._recent.append(np.asarray(action14, float).copy())
        self._step += 1
        return teleop
