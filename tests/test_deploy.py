"""The asynchronous 30 Hz deployment loop and its safety layer: the speed and joint-limit clamps on an adversarial
policy, the ramp into the first action, the RTC prefix sized from measured latency, and what happens when the
policy is lost (hold, then home, never a jump) or the e-stop is pressed."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from abc_core import layout
from abc_core.robot.deploy import DeployConfig, Deployment
from abc_core.robot.safety import GRIPPERS, SafetyFilter, SafetyLimits
from abc_core.sim.station import HOME


class KinematicRobot:
    """A robot whose joints are wherever they were last sent (no dynamics), with a blank camera."""

    def __init__(self, start: np.ndarray):
        self.state = np.asarray(start, float).copy()
        self.sent: list[np.ndarray] = []

    def get_observation(self) -> dict:
        blank = np.zeros((8, 8, 3), np.uint8)
        return {"images": {r: blank for r in layout.CAMERA_ROLES}, "state": self.state.copy()}

    def send_action(self, action14: np.ndarray) -> None:
        self.state = np.asarray(action14, float).copy()
        self.sent.append(self.state)


def limits(**overrides) -> SafetyLimits:
    return SafetyLimits.yam(**overrides)


def max_step(sent: list[np.ndarray]) -> np.ndarray:
    return np.abs(np.diff(np.stack(sent), axis=0)).max(axis=0)


def test_the_speed_and_joint_clamps_hold_on_an_adversarial_chunk():
    lim = limits(ramp_s=0)
    rng = np.random.default_rng(0)

    def wild(observation, prefix):
        chunk = rng.choice([-10.0, 10.0], size=(layout.CHUNK, layout.DIM))  # far outside every limit
        chunk[::3] = np.nan  # and some garbage
        return chunk

    robot = KinematicRobot(HOME)
    result = Deployment(robot, wild, SafetyFilter(lim), DeployConfig(horizon=4)).run(60)
    assert result.chunks >= 5 and result.policy_steps > 30
    steps = max_step([HOME, *robot.sent])
    assert (steps <= lim.per_step() + 1e-12).all(), steps
    sent = np.stack(robot.sent)
    assert (sent >= lim.lower - 1e-12).all() and (sent <= lim.upper + 1e-12).all()
    assert result.clamped > 30


def test_the_first_action_is_ramped_into():
    lim = limits(ramp_s=1.0, ramp_start=0.1)
    target = HOME.copy()
    target[0] += 1.0  # a full radian away

    robot = KinematicRobot(HOME)
    Deployment(robot, lambda o, p: np.tile(target, (layout.CHUNK, 1)), SafetyFilter(lim)).run(45)
    moves = np.abs(np.diff(np.stack([HOME, *robot.sent])[:, 0]))
    moving = moves[moves > 0]
    full = lim.max_speed / layout.FPS
    assert moving[0] == pytest.approx(0.1 * full, rel=0.05)  # the first step at a tenth of the speed limit
    assert moving.max() <= full + 1e-12 and (np.diff(moving[:20]) >= -1e-12).all()  # rising, never above it


def test_the_prefix_follows_the_measured_latency_and_is_what_was_executing():
    lim = limits(ramp_s=0)
    seen = []
    path = HOME + np.linspace(0, 0.5, 400)[:, None] * (np.arange(layout.DIM) % 7 != 6)
    state = {"i": 0}

    def slow(observation, prefix):
        time.sleep(0.1)  # 100 ms: three control steps
        seen.append(None if prefix is None else prefix.copy())
        i = state["i"]
        chunk = path[i: i + layout.CHUNK].copy()
        if prefix is not None:
            chunk[: len(prefix)] = prefix
        state["i"] += 8
        return chunk

    robot = KinematicRobot(HOME)
    result = Deployment(robot, slow, SafetyFilter(lim), DeployConfig(horizon=8)).run(90)
    assert result.prefixes[0] == 0 and max(result.prefixes[2:]) >= 4  # none at first; ⌈0.1 s × 30⌉ + 1 measured
    assert all(lat >= 0.1 for lat in result.latencies)
    # every prefix sent is exactly the actions the robot went on to execute while that chunk was computed
    sent = np.stack(robot.sent)
    for prefix in [p for p in seen if p is not None][1:]:
        hits = [i for i in range(len(sent) - len(prefix)) if np.allclose(sent[i: i + len(prefix)], prefix)]
        assert hits, "a prefix that the robot never executed"


def test_a_lost_policy_holds_then_goes_home_without_a_jump():
    lim = limits(ramp_s=0)
    away = HOME.copy()
    away[[0, 1, 8]] += [0.6, 0.4, -0.3]
    calls = {"n": 0}

    def dies(observation, prefix):
        calls["n"] += 1
        if calls["n"] > 3:
            raise ConnectionError("server gone")
        return np.tile(away, (layout.CHUNK, 1))

    robot = KinematicRobot(HOME)
    cfg = DeployConfig(horizon=8, hold_s=0.5)
    result = Deployment(robot, dies, SafetyFilter(lim), cfg).run(300)
    assert result.stop_reason == "policy lost: server gone"
    phases = [s.phase for s in result.steps]
    assert "hold" in phases and phases[-1] == "home"
    held = [s.command for s in result.steps if s.phase == "hold"]
    assert len(held) == 15 and all(np.array_equal(h, held[0]) for h in held)
    np.testing.assert_allclose(robot.sent[-1][[0, 1, 8]], HOME[[0, 1, 8]], atol=1e-9)
    assert (max_step([HOME, *robot.sent]) <= lim.per_step() + 1e-12).all()


def test_a_stalled_policy_trips_the_deadline():
    stall = threading.Event()

    def stalls(observation, prefix):
        if stall.is_set():
            time.sleep(5)
        stall.set()
        return np.tile(HOME, (layout.CHUNK, 1))

    robot = KinematicRobot(HOME)
    cfg = DeployConfig(horizon=4, deadline_s=0.3, hold_s=0.2, home_s=0.2)
    t0 = time.perf_counter()
    result = Deployment(robot, stalls, SafetyFilter(limits()), cfg).run(300)
    assert result.stop_reason == "policy lost: no action for 0.3 s"
    assert time.perf_counter() - t0 < 3


def test_the_e_stop_holds_and_does_not_go_home():
    lim = limits(ramp_s=0)
    away = HOME.copy()
    away[2] += 0.5
    robot = KinematicRobot(HOME)
    pressed = {"at": 20}
    result = Deployment(robot, lambda o, p: np.tile(away, (layout.CHUNK, 1)), SafetyFilter(lim),
                        DeployConfig(hold_s=0.3)).run(300, estop=lambda: len(robot.sent) >= pressed["at"])
    assert result.stop_reason == "e-stop"
    assert {s.phase for s in result.steps[20:]} == {"hold"}
    assert all(np.array_equal(s.command, robot.sent[19]) for s in result.steps[20:])


def test_grippers_are_clamped_to_their_stroke():
    filt = SafetyFilter(limits(ramp_s=0))
    filt.start(HOME)
    command = HOME.copy()
    for _ in range(60):
        target = HOME.copy()
        target[GRIPPERS] = [5.0, -5.0]
        command = filt(target)
    assert command[GRIPPERS].tolist() == [1.0, 0.0]


def test_an_operator_takes_over_and_hands_back_with_their_last_commands_as_the_prefix():
    lim = limits(ramp_s=0)
    prefixes = []
    operator_pose = HOME.copy()
    operator_pose[0] += 0.3

    def policy(observation, prefix):
        prefixes.append(None if prefix is None else prefix.copy())
        chunk = np.tile(HOME, (layout.CHUNK, 1))
        if prefix is not None:
            chunk[: len(prefix)] = prefix
        return chunk

    robot = KinematicRobot(HOME)
    steps = {"n": 0}

    def operator(observation):
        steps["n"] += 1
        return operator_pose if 20 < steps["n"] <= 50 else None

    result = Deployment(robot, policy, SafetyFilter(lim), DeployConfig(horizon=8)).run(90, teleop=operator)
    phases = [s.phase for s in result.steps]
    assert phases[20:50] == ["teleop"] * 30 and "teleop" not in phases[50:]
    operated = [s.command for s in result.steps[20:50]]
    assert operated[-1][0] == pytest.approx(HOME[0] + 0.3)  # the operator's pose, reached at the speed limit
    handback = next(p for p in prefixes if p is not None and np.allclose(p[-1], operated[-1]))
    np.testing.assert_allclose(handback, np.stack(operated)[-len(handback):])  # exactly what they executed
    after = [s for s in result.steps[50:] if s.phase == "policy"]
    assert after and not np.allclose(after[0].command, operated[-1])  # the policy went on, not back over it
