"""What stands between a policy's actions and the motors: every command is clamped to the joints' limits and to a
per-joint speed, and the speed limit ramps up from a fraction over the first second of an episode, so the arms
ease into the first action instead of jumping to it. The same filter moves the arms home or holds them when the
policy is lost or the e-stop is pressed."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from abc_core import layout

GRIPPERS = list(layout.GRIPPER_INDICES)
ARMS = [i for i in range(layout.DIM) if i not in GRIPPERS]


@dataclass
class SafetyLimits:
    lower: np.ndarray  #: (14,) joint limits (grippers 0)
    upper: np.ndarray  #: (14,) (grippers 1)
    max_speed: float = 1.5  #: rad/s per arm joint
    gripper_speed: float = 2.0  #: full strokes per second
    ramp_s: float = 1.0  #: the speed limit rises from `ramp_start` of itself to all of it over this long
    ramp_start: float = 0.1
    home: np.ndarray | None = None  #: (14,) where `go_home` takes the arms

    def __post_init__(self):
        self.lower, self.upper = np.asarray(self.lower, float), np.asarray(self.upper, float)
        if self.lower.shape != (layout.DIM,) or self.upper.shape != (layout.DIM,) or (self.lower > self.upper).any():
            raise ValueError(f"joint limits: expected lower <= upper, {layout.DIM} each")
        if self.max_speed <= 0 or self.gripper_speed <= 0:
            raise ValueError(f"max_speed {self.max_speed}, gripper_speed {self.gripper_speed}: expected > 0")

    @classmethod
    def yam(cls, **overrides) -> SafetyLimits:
        """The YAM station's limits (I2RT's model) and home pose."""
        from abc_core.sim.station import HOME, joint_limits

        lower, upper = joint_limits()
        return cls(lower, upper, **{"home": HOME.copy(), **overrides})

    def per_step(self) -> np.ndarray:
        """The largest change of each of the 14 dimensions in one control step at full speed."""
        step = np.full(layout.DIM, self.max_speed / layout.FPS)
        step[GRIPPERS] = self.gripper_speed / layout.FPS
        return step


@dataclass
class SafetyFilter:
    """Turns targets into commands one 30 Hz step at a time; `start(state)` at the beginning of each episode."""

    limits: SafetyLimits
    last: np.ndarray | None = field(default=None, init=False)
    steps: int = field(default=0, init=False)
    clamped: int = field(default=0, init=False)  #: steps where the speed clamp cut the target short

    def start(self, state: np.ndarray) -> None:
        self.last = np.clip(np.asarray(state, float), self.limits.lower, self.limits.upper)
        self.steps, self.clamped = 0, 0

    def ramp(self) -> float:
        lim = self.limits
        if lim.ramp_s <= 0:
            return 1.0
        return min(1.0, lim.ramp_start + (1.0 - lim.ramp_start) * self.steps / (lim.ramp_s * layout.FPS))

    def __call__(self, target: np.ndarray) -> np.ndarray:
        """The command for this step: `target` within the joint limits, and no further from the last command than
        the (ramped) speed limit allows. A non-finite target holds the last command."""
        if self.last is None:
            raise RuntimeError("SafetyFilter used before start(state)")
        target = np.asarray(target, float)
        if target.shape != (layout.DIM,) or not np.isfinite(target).all():
            target = self.last
        wanted = np.clip(target, self.limits.lower, self.limits.upper)
        reach = self.limits.per_step() * self.ramp()
        command = self.last + np.clip(wanted - self.last, -reach, reach)
        self.clamped += bool(np.abs(command - wanted).max() > 1e-9)
        self.last, self.steps = command, self.steps + 1
        return command.copy()

    def hold(self) -> np.ndarray:
        """The last command again: the arms stay where they were sent."""
        if self.last is None:
            raise RuntimeError("SafetyFilter used before start(state)")
        return self.last.copy()

    def toward_home(self) -> np.ndarray:
        """One step toward the home pose at the speed limit (grippers left as they are, so nothing held drops)."""
        if self.limits.home is None:
            return self.hold()
        target = np.asarray(self.limits.home, float).copy()
        target[GRIPPERS] = self.last[GRIPPERS]
        return self(target)

    def at_home(self, tolerance: float = 1e-3) -> bool:
        home = self.limits.home
        return home is None or np.abs(self.last[ARMS] - np.asarray(home)[ARMS]).max() <= tolerance
