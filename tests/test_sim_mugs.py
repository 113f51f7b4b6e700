"""The mugs task: upside-down mugs from primitives, a rubric scored from real physics, and its demonstrator."""

import numpy as np
import pytest
from conftest import demonstrate_on, seeded_placement, settle

from abc_core.sim.experts.base import HOME, Driver, style
from abc_core.sim.experts.mugs import demonstrate
from abc_core.sim.station import CENTRE_Y, GRIPPER_STROKE
from abc_core.sim.tasks.base import set_free_pose
from abc_core.sim.tasks.mugs import MUG_RADIUS, Mugs


@pytest.fixture(scope="module")
def mugs():
    task = Mugs()
    return task, task.make_station()


def bottoms(station):
    return np.array([station.data.body(f"mug{i}").xpos for i in range(2)])


def test_scene_has_two_hollow_mugs_the_open_gripper_fits_round(mugs):
    task, station = mugs
    for i in range(2):
        mass = station.model.body_subtreemass[station.model.body(f"mug{i}").id]
        assert 0.15 <= mass <= 0.25
    assert 2 * MUG_RADIUS < 2 * GRIPPER_STROKE - 0.015  # room to spare between the open pads
    with pytest.raises(ValueError, match="expected 1 or 2"):
        Mugs(3)
    one = Mugs(1)
    alone = one.make_station()
    one.reset(alone, seed=0, joints14=HOME)
    assert alone.data.body("mug0").xpos[1] > CENTRE_Y and one.rubric(alone).max_score == 3


def test_placement_is_seeded_and_the_mugs_rest_upside_down(mugs):
    task, station = mugs
    first = seeded_placement(task, station, bottoms)
    assert first[0, 1] > CENTRE_Y > first[1, 1]  # one on each arm's side
    settle(task, station)
    for i in range(2):
        assert task.axis(station, i)[2] < -0.99 and abs(task.lowest_point(station, i)) < 0.002
    r = task.rubric(station)
    assert (r.score, r.max_score, r.strict_success) == (0, 6, False)


def test_a_mug_stood_upright_without_the_gripper_scores_only_placed_upright(mugs):
    task, station = mugs
    task.reset(station, seed=1, joints14=HOME)
    x, y = station.data.body("mug0").xpos[:2]
    set_free_pose(station, "mug0", [x, y, 0.001])  # right side up, never touched
    settle(task, station)
    r = task.rubric(station)
    assert r.items["mug0 placed upright"] == 1 and r.score == 1


def test_a_mug_grasped_and_dropped_upside_down_scores_only_grasped(mugs):
    task, station = mugs
    task.reset(station, seed=0, joints14=HOME)
    driver = Driver(station, style("careful"), np.random.default_rng(0))
    for action, label in demonstrate(task, driver):
        if label == "tip over":  # lifted, still upside down: let go instead of turning it
            break
        station.step(action)
        task.observe(station)
    for action, _ in driver.move("release", 0.3, grip={"left": 1.0}):
        station.step(action)
        task.observe(station)
    settle(task, station, 1.5, driver.command)
    assert task.axis(station, 0)[2] < -0.9
    r = task.rubric(station)
    assert r.items == {"mug0 grasped": 1, "mug0 flipped": 0, "mug0 placed upright": 0,
                       "mug1 grasped": 0, "mug1 flipped": 0, "mug1 placed upright": 0}


@pytest.mark.parametrize("name", ["careful", "fast", "sloppy"])
def test_expert_turns_both_mugs_right_side_up(mugs, name):
    task, station = mugs
    labels, steps, driver = demonstrate_on(task, station, 0, name)
    r = task.rubric(station)
    assert r.strict_success, r.items
    assert steps / 30 < task.time_limit_s
    assert {"reach mug", "grasp", "lift", "tip over", "flip", "place", "release", "return home"} <= labels
    assert np.allclose(driver.command, HOME)
