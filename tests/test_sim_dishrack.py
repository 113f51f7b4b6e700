"""The dishrack task: two plates, a rack with slots, a per-plate rubric (picked up, in the rack, placed on edge)
scored from real MuJoCo states, and the scripted demonstrator."""

import mujoco
import numpy as np
import pytest
from conftest import settle

from abc_core.sim.experts.base import HOME, Driver, style
from abc_core.sim.experts.dishrack import demonstrate
from abc_core.sim.station import CENTRE_Y, SIDES
from abc_core.sim.tasks.base import set_free_pose
from abc_core.sim.tasks.dishrack import PLATE_REST_Z, Dishrack


@pytest.fixture(scope="module")
def dishrack():
    task = Dishrack()
    return task, task.make_station()


def plates(task, station):
    return np.array([task.plate(station, i)[0] for i in range(2)])


def test_placement_is_seeded_and_plates_rest_flat(dishrack):
    task, station = dishrack
    assert station.model.body("rack").mocapid[0] >= 0 and station.model.joint("plate1").type == 0  # free joint
    task.reset(station, seed=3, joints14=HOME)
    first, rack = plates(task, station), task.rack_centre(station)
    task.reset(station, seed=3, joints14=HOME)
    assert np.allclose(first, plates(task, station)) and np.allclose(rack, task.rack_centre(station))
    task.reset(station, seed=4, joints14=HOME)
    assert not np.allclose(first, plates(task, station))
    assert first[0, 1] > CENTRE_Y > first[1, 1]  # one plate on each arm's side
    settle(task, station)
    for i in range(2):
        centre, normal = task.plate(station, i)
        assert abs(centre[2] - PLATE_REST_Z) < 0.002 and normal[2] > 0.999  # lying flat on its foot
    r = task.rubric(station)
    assert (r.score, r.max_score, r.progress, r.strict_success) == (0, 6, 0.0, False)


def facing(normal):
    """The orientation of a plate whose face normal is `normal`."""
    quat = np.empty(4)
    mujoco.mju_quatZ2Vec(quat, np.asarray(normal, float) / np.linalg.norm(normal))
    return quat


def plate_items(rubric, i):
    return {k: v for k, v in rubric.items.items() if k.startswith(f"plate{i} ")}


def test_plates_standing_in_the_slots_score_in_rack_and_placed(dishrack):
    task, station = dishrack
    task.reset(station, seed=0, joints14=HOME)
    # a plate lying flat across the tines, either way up, is on the rack, but not in it
    for face in (1, -1):
        set_free_pose(station, "plate1", task.rack_centre(station) + [0, 0, 0.16], facing([0, 0, face]))
        settle(task, station, 1.5)
        assert task.rubric(station).score == 0 and "rack" in task.touching(station, 1)
    # let go of in their slots a little off vertical, the plates fall against the tines and stay there: a plate
    # leaning in its slot is placed correctly, however far it leans (the slot's tines decide that, not the rubric)
    for i, (side, lean) in enumerate(zip(SIDES, (0.2, -0.2), strict=True)):
        set_free_pose(station, f"plate{i}", task.slot_centre(station, side) + [0, 0, 0.01], facing([0, 1, lean]))
    settle(task, station, 1.5)
    r = task.rubric(station)
    assert r.items == {"plate0 picked up": 0, "plate0 in rack": 1, "plate0 placed correctly": 1,
                       "plate1 picked up": 0, "plate1 in rack": 1, "plate1 placed correctly": 1}
    leans = [np.degrees(np.arcsin(abs(task.plate(station, i)[1][2]))) for i in range(2)]
    assert max(leans) > 10  # really leaning on the tines, not balanced on edge
    # one dropped in across the slots, face along the rack's rows: in the rack, not placed correctly; the other
    # plate's score does not change
    set_free_pose(station, "plate1", task.slot_centre(station, "right") + [0, 0, 0.02], facing([1, 0, 0]))
    settle(task, station, 1.5)
    after = task.rubric(station)
    assert plate_items(after, 1) == {"plate1 picked up": 0, "plate1 in rack": 1, "plate1 placed correctly": 0}
    assert plate_items(after, 0) == plate_items(r, 0) and after.score == 3


def test_a_plate_picked_up_then_dropped_on_the_table_scores_only_picked_up(dishrack):
    task, station = dishrack
    task.reset(station, seed=0, joints14=HOME)
    driver = Driver(station, style("careful"), np.random.default_rng(0))
    lifted = False
    for action, label in demonstrate(task, driver):
        if lifted and label != "lift":
            break  # the plate is up in the hand: the operator lets go here instead of carrying it to the rack
        lifted = label == "lift"
        station.step(action)
        task.observe(station)
    assert task.rubric(station).items["plate0 picked up"] == 1  # the left arm goes first
    let_go = driver.command.copy()
    let_go[6] = 1.0
    settle(task, station, 2.0, let_go)
    assert task.touching(station, 0) == {"table"}  # let go of, back on the table
    r = task.rubric(station)
    assert r.score == 1 and r.items["plate0 picked up"] == 1


@pytest.mark.parametrize("name, seed", [("careful", 0), ("fast", 0), ("sloppy", 1)])
def test_the_expert_loads_both_plates(name, seed):
    task = Dishrack()
    station = task.make_station()
    task.reset(station, seed, HOME)
    driver = Driver(station, style(name), np.random.default_rng(seed))
    labels = []
    for action, label in demonstrate(task, driver):
        station.step(action)
        task.observe(station)
        labels.append(label)
    assert len(labels) / 30 < task.time_limit_s
    assert {"reach plate", "grasp", "lift", "move over rack", "insert", "release", "return home"} <= set(labels)
    assert np.allclose(station.state()[:6], HOME[:6], atol=0.05)  # back home
    assert task.rubric(station).strict_success
