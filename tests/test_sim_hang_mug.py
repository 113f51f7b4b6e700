"""The hang_mug task: a mug rack with collidable pegs and a mug whose handle really hangs on one, a rubric scored from
real physics (grasped, the peg through the handle's loop, hanging alone and still for 2 s), its demonstrator in every
style, and its demonstrations through the data pipeline."""

import mujoco
import numpy as np
import pytest
from conftest import demonstrate_on, demos_through_prepare_data, seeded_placement, settle

from abc_core.sim.experts.base import HOME
from abc_core.sim.station import CENTRE_Y
from abc_core.sim.tasks.base import set_free_pose
from abc_core.sim.tasks.hang_mug import HANDLE_YAW, HANG_S, HangMug, peg_direction, peg_root


@pytest.fixture(scope="module")
def rack():
    task = HangMug()
    return task, task.make_station()


def thread(task, station, i: int, side: str, along: float, below: float = 0.0125) -> None:
    """Put mug i upright with its handle's loop on `side`'s peg, `along` from its root, the loop's middle `below` the
    peg (the upper strut then just above it)."""
    set_free_pose(station, f"mug{i}", [0, 0, 0.5])
    mujoco.mj_forward(station.model, station.data)
    loop = task.loop_centre(station, i) - task.mug(station, i)[0]
    set_free_pose(station, f"mug{i}", peg_root(side) + along * peg_direction(side) - loop - [0, 0, below])
    mujoco.mj_forward(station.model, station.data)


def test_placement_is_seeded_upright_with_the_handle_turned_away(rack):
    task, station = rack
    first = seeded_placement(task, station, lambda s: task.mug(s, 0)[0])
    task.reset(station, seed=3, joints14=HOME)
    settle(task, station)
    origin, rot = task.mug(station, 0)
    assert np.allclose(origin[:2], first[:2], atol=1e-3) and abs(origin[2]) < 1e-3 and rot[2, 2] > 0.999
    assert origin[1] > CENTRE_Y  # the left arm's side
    assert abs(np.arctan2(rot[1, 0], rot[0, 0])) <= HANDLE_YAW + 1e-3
    r = task.rubric(station)
    assert (r.score, r.max_score) == (0, 3)
    assert HangMug(2).rubric(HangMug(2).make_station()).max_score == 6
    with pytest.raises(ValueError, match="expected 1 or 2"):
        HangMug(3)


def test_a_mug_threaded_on_a_peg_by_hand_hangs_from_it(rack):
    task, station = rack
    task.reset(station, seed=0, joints14=HOME)
    thread(task, station, 0, "left", 0.09)
    assert task.rubric(station).items["mug0 handle over a peg"] == 1
    settle(task, station, 1.0)
    r = task.rubric(station)
    assert r.items["mug0 handle over a peg"] == 1 and r.items["mug0 hanging"] == 0  # swinging, or not for 2 s yet
    settle(task, station, HANG_S + 2.0)  # it comes to rest within a second or two
    r = task.rubric(station)
    assert r.items == {"mug0 grasped": 0, "mug0 handle over a peg": 1, "mug0 hanging": 1}
    assert task.mug(station, 0)[0][2] > 0.05  # off the table: the peg carries it
    # beside the peg instead of on it, the same mug falls to the table
    task.reset(station, seed=0, joints14=HOME)
    thread(task, station, 0, "left", 0.09)
    set_free_pose(station, "mug0", task.mug(station, 0)[0] + [-0.04, 0, 0])
    mujoco.mj_forward(station.model, station.data)
    assert task.rubric(station).items["mug0 handle over a peg"] == 0
    settle(task, station, HANG_S + 1.0)
    assert task.rubric(station).score == 0 and task.mug(station, 0)[0][2] < 0.02


def test_a_mug_off_the_table_but_not_in_the_pads_is_not_grasped(rack):
    task, station = rack
    task.reset(station, seed=0, joints14=HOME)
    set_free_pose(station, "mug0", [0.3, CENTRE_Y + 0.15, 0.3])  # falling through the air
    mujoco.mj_forward(station.model, station.data)
    station.step(HOME)
    task.observe(station)
    assert task.mug(station, 0)[0][2] > 0.2 and task.rubric(station).items["mug0 grasped"] == 0


@pytest.mark.parametrize("name", ["careful", "fast", "sloppy"])
def test_the_expert_hangs_the_mug(rack, name):
    task, station = rack
    labels, steps, driver = demonstrate_on(task, station, 1, name)
    r = task.rubric(station)
    assert r.strict_success, r.items  # grasped latched on the way, hanging alone at the end
    assert task.grasped == [True] and not task.touching_table(station, 0)
    assert steps / 30 < task.time_limit_s
    assert {"reach mug", "grasp", "lift", "move mug to rack", "thread handle", "hang", "release", "retreat",
            "return home"} <= labels
    assert np.allclose(driver.command, HOME)


def test_both_arms_hang_a_mug_each():
    task = HangMug(2)
    station = task.make_station()
    demonstrate_on(task, station, 2, "careful")
    r = task.rubric(station)
    assert r.strict_success, r.items


def test_hang_mug_demos_go_through_prepare_data(workspace, tmp_path, prefect_harness):
    rows, labels, _ = demos_through_prepare_data(workspace, tmp_path / "sim", "hang_mug")
    assert rows == [("hang_mug-seed00000", "op-careful", "indexed"), ("hang_mug-seed00001", "op-fast", "indexed")]
    assert {"reach mug", "thread handle", "hang"} <= labels
