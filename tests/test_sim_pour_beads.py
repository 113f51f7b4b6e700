"""The pour_beads task: a cup of frictionless beads (three slides each) and a bowl, a rubric scored from real physics
(the cup grasped, half and nine in ten of the beads out of the cup and in the bowl, the cup set down upright beside
the bowl), its demonstrator in every style, and its demonstrations through the data pipeline."""

import mujoco
import numpy as np
import pytest
from conftest import demonstrate_on, demos_through_prepare_data, seeded_placement, settle

from abc_core.sim.experts.base import HOME
from abc_core.sim.station import CENTRE_Y
from abc_core.sim.tasks.base import set_free_pose
from abc_core.sim.tasks.pour_beads import BEAD_RADIUS, BEADS, BOWL_HEIGHT, CUP_HEIGHT, PourBeads


@pytest.fixture(scope="module")
def pour():
    task = PourBeads()
    return task, task.make_station()


def beads(station):
    return np.array([station.data.body(f"bead{i}").xpos for i in range(BEADS)])


def test_placement_is_seeded_and_the_beads_settle_in_the_cup(pour):
    task, station = pour
    seeded_placement(task, station, beads)
    sides = set()
    for seed in range(6):
        task.reset(station, seed=seed, joints14=HOME)
        settle(task, station)
        bottom, axis = task.cup(station)
        assert axis[2] > 0.999 and abs(bottom[2]) < 1e-3  # standing on the table
        assert task.in_cup(station) == BEADS and task.in_bowl(station) == 0
        assert (beads(station)[:, 2] < CUP_HEIGHT).all()  # settled below the rim
        assert (bottom[1] > CENTRE_Y) == (task.arm == "left")
        sides.add(task.arm)
        assert task.rubric(station).score == 0
    assert sides == {"left", "right"}  # the seed picks the arm


def test_beads_put_in_the_bowl_by_hand_score_and_beads_in_a_cup_stood_in_the_bowl_do_not(pour):
    task, station = pour
    task.reset(station, seed=0, joints14=HOME)
    bowl = task.bowl_centre(station)
    half = BEADS // 2
    for i in range(half):  # out of the cup and dropped into the bowl
        task.set_bead(station, i, bowl + [0.02 * np.cos(i), 0.02 * np.sin(i), BOWL_HEIGHT + 0.02 * i])
    settle(task, station, 1.5)
    assert task.in_bowl(station) == half
    assert task.rubric(station).items == {"cup grasped": 0, "half the beads in the bowl": 1,
                                          "nine in ten beads in the bowl": 0, "cup set down upright": 0}
    for i in range(half, BEADS):
        task.set_bead(station, i, bowl + [0.02 * np.cos(i), 0.02 * np.sin(i), BOWL_HEIGHT + 0.02 * (i - half)])
    settle(task, station, 1.5)
    assert task.in_bowl(station) == BEADS and task.rubric(station).items["nine in ten beads in the bowl"] == 1
    # the whole cup, beads and all, stood in the bowl: the beads still in it are not in the bowl
    set_free_pose(station, "cup", [*bowl[:2], 0.01])
    for i in range(half, BEADS):
        task.set_bead(station, i, [*bowl[:2], 0.02 + 2.1 * BEAD_RADIUS * (i - half)])
    mujoco.mj_forward(station.model, station.data)
    settle(task, station, 1.5)
    assert task.in_cup(station) >= BEADS - half - 1 and task.in_bowl(station) <= half + 1
    assert not task.set_down(station)  # upright and let go of, but in the bowl


@pytest.mark.parametrize("name", ["careful", "fast", "sloppy"])
def test_the_expert_pours_the_beads_and_sets_the_cup_down(pour, name):
    task, station = pour
    labels, steps, driver = demonstrate_on(task, station, 1, name)
    r = task.rubric(station)
    assert r.strict_success, r.items
    assert task.in_cup(station) == 0
    assert steps / 30 < task.time_limit_s
    assert {"reach cup", "grasp", "lift", "move cup over bowl", "pour", "tilt back", "put cup down", "release",
            "retreat", "return home"} <= labels
    assert np.allclose(driver.command, HOME)


def test_pour_beads_demos_go_through_prepare_data(workspace, tmp_path, prefect_harness):
    rows, labels, _ = demos_through_prepare_data(workspace, tmp_path / "sim", "pour_beads")
    assert rows == [("pour_beads-seed00000", "op-careful", "indexed"), ("pour_beads-seed00001", "op-fast", "indexed")]
    assert {"reach cup", "pour", "tilt back", "put cup down"} <= labels
