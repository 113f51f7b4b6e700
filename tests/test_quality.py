"""Episode quality checks on a rendered sim demonstration and crafted bad copies of it: each check flags its
own defect and nothing else, prepare-data runs them, and an unreadable cache fails only its episode."""

import threading
import time

import numpy as np
import pytest
from typer.testing import CliRunner

from abc_cli.main import app
from abc_core.formats import recorder
from abc_core.sim.demos import DemoSpec, record_demo
from catalog import Catalog

runner = CliRunner()


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    folder, info = record_demo(DemoSpec("bottles", 3, "fast", image_size=64, task_options={"bottles": 1}),
                               tmp_path_factory.mktemp("demo"))
    assert info.rubric.strict_success
    ep = recorder.read(folder.as_uri())
    return ep, list(ep.frames())


def write(root, ep, frames, name, states=None, actions=None, steps=None):
    states = ep.states if states is None else states
    actions = ep.actions if actions is None else actions
    steps = len(states) if steps is None else steps
    recorder.write_episode(root, episode_id=name, task="bottles", prompt=ep.prompt, operator_id=ep.operator_id,
                           states=states[:steps], actions=actions[:steps], frames=frames[:steps],
                           subtasks=[s for s in ep.subtasks if s.end_step <= steps])


def moving_stretch(ep) -> tuple[int, str]:
    """A step inside a stretch where one arm moves, and that arm (the frozen copy freezes its wrist camera)."""
    for side, joints in (("left", slice(0, 6)), ("right", slice(7, 13))):
        speed = np.abs(np.diff(ep.states[:, joints], axis=0)).max(axis=1)
        moving = np.flatnonzero(np.convolve(speed > 0.005, np.ones(15), "valid") == 15)
        if len(moving):
            return int(moving[0]), side
    raise AssertionError("no arm moves for 15 steps in the demo")


class Overlap:
    """Wraps a function and counts how many calls of it ran at once, at most."""

    def __init__(self, function):
        self.function, self.running, self.most, self.lock = function, 0, 0, threading.Lock()

    def __call__(self, *args, **kwargs):
        with self.lock:
            self.running += 1
            self.most = max(self.most, self.running)
        try:
            time.sleep(0.2)  # long enough that unbounded workers would all overlap
            return self.function(*args, **kwargs)
        finally:
            with self.lock:
                self.running -= 1


@pytest.mark.usefixtures("prefect_harness")
def test_each_check_flags_its_defect(demo, workspace, tmp_path, monkeypatch):
    import tasks.index
    import tasks.quality
    from flows.prepare_data import prepare_data

    ep, frames = demo
    n = len(frames)
    raw = tmp_path / "raw"
    write(raw, ep, frames, "good")
    k, side = moving_stretch(ep)
    frozen = [dict(f) for f in frames]
    for t in range(k + 1, k + 12):
        frozen[t][side] = frames[k][side]  # a wrist camera stops while its arm moves
    write(raw, ep, frozen, "frozen", steps=n - 3)
    arm = 0 if side == "left" else 7  # a state that moves while its wrist camera does not is a frozen camera:
    # the jump goes to the arm that moves there, whose camera moves too
    states = ep.states.copy()
    states[:, arm + 1] -= 4.0  # joint 2 miscalibrated: below its limit (0); constant, so it moves no faster
    write(raw, ep, frames, "range", states=states, steps=n - 6)
    states = ep.states.copy()
    states[k + 5:, arm] += 1.0  # a 1 rad jump in one step: 30 rad/s
    write(raw, ep, frames, "spike", states=states, steps=n - 9)
    states = ep.states.copy()
    states[50:60, 6] = 1.3  # the left gripper past fully open
    write(raw, ep, frames, "gripper", states=states, steps=n - 12)
    pad = 2 * n  # the operator waited twice the task's length before starting: idle, and far too long
    write(raw, ep, frames[:1] * pad + frames, "idle", states=np.vstack([ep.states[:1].repeat(pad, 0), ep.states]),
          actions=np.vstack([ep.actions[:1].repeat(pad, 0), ep.actions]))

    checks, indexing = Overlap(tasks.quality.check_episode), Overlap(tasks.index.verify_index)
    monkeypatch.setattr(tasks.quality, "check_episode", checks)
    monkeypatch.setattr(tasks.index, "verify_index", indexing)
    result = prepare_data([str(raw)], "recorder", "checks", val_fraction=0.0, image_size=64)
    assert checks.most == indexing.most == 2  # its 2 workers, not a thread per episode
    assert result["quality"] == [{"checked": 6, "failed": 0, "flags": {
        "frozen camera": 1, "out of range": 1, "velocity spike": 1, "gripper range": 1, "idle": 1}}]
    catalog = Catalog(workspace.catalog_path)
    flags = {r["episode_id"]: r for r in catalog.view("episode_flags")}
    assert {e: r["flags"] for e, r in flags.items()} == {
        "good": [], "frozen": ["frozen camera"], "range": ["out of range"], "spike": ["velocity spike"],
        "gripper": ["gripper range"], "idle": ["idle", "duration"]}
    assert flags["frozen"]["frozen_camera"] == side and 11 <= flags["frozen"]["frozen_steps"] <= 12
    assert flags["range"]["out_of_range"] > 0 and flags["spike"]["max_joint_speed"] > 25
    assert flags["gripper"]["gripper_max"] == pytest.approx(1.3)
    assert flags["idle"]["idle_fraction"] > 0.6 and flags["idle"]["duration_z"] > 3.5
    assert flags["good"]["checked"] and abs(flags["good"]["duration_z"]) < 3.5

    again = runner.invoke(app, ["data", "check"])  # nothing new to check
    assert again.exit_code == 0 and "checked 0 episodes" in again.output

    video = next((workspace.dataset_cache("checks")).glob("*/episode_spike/combined_camera-images-rgb.mp4"))
    video.write_bytes(video.read_bytes()[: video.stat().st_size // 3])  # the cache went bad after indexing
    rechecked = runner.invoke(app, ["data", "check", "--recheck"])
    assert rechecked.exit_code == 3 and "checked 5 episodes, 1 failed" in rechecked.output
    failed = catalog.rows("SELECT episode_id, failed_stage, error FROM episodes WHERE status = 'failed'")
    assert [(r["episode_id"], r["failed_stage"]) for r in failed] == [("spike", "quality")]
    assert "episode_spike" in failed[0]["error"]
    assert "spike" not in {r["episode_id"] for r in catalog.view("episode_flags")}


class Frames:
    """Stands in for a CacheEpisode: its stacked grey frames (top, left, right; each 224 square)."""

    def __init__(self, frames):
        self._frames = frames

    def frames(self, mode):
        assert mode == "gray"
        return iter(self._frames)


def test_a_fixed_camera_seeing_a_small_motion_and_a_slowly_turning_one_are_not_frozen():
    from abc_core.data.quality import repeated_frames

    rng = np.random.default_rng(0)
    scene = rng.integers(60, 200, (3 * 224, 224)).astype(np.uint8)
    frames, left = [], scene[224:448].copy()
    for t in range(12):
        frame = scene.copy()
        frame[20:28, 20 + 10 * t:28 + 10 * t] = 255  # top camera: an 8×8 px gripper crossing its view (0.1 % of it)
        left += rng.random(left.shape) < 0.4  # left: a slow change, 0.4 levels a step on average
        frame[224:448] = left
        frames.append(frame)  # right: frozen
    repeated = repeated_frames(Frames(frames))
    assert not repeated[1:, 0].any()  # each step changes 128 px by 60+ levels, a mean change under 0.5
    assert repeated[1:, 1].sum() <= 6  # each step is under the mean's threshold, but they add up
    assert repeated[1:, 2].all()
