"""The handover task: a baton on one arm's side and a zone on the other's, a rubric scored from real physics
(picked up by the first arm, held by the second alone, placed in the zone), its demonstrator in every style and
from either side, and its demonstrations through the data pipeline."""

import numpy as np
import pytest
from conftest import demos_through_prepare_data, settle

from abc_core.sim.experts.base import HOME, Driver, style
from abc_core.sim.experts.handover import demonstrate
from abc_core.sim.station import CENTRE_Y
from abc_core.sim.tasks.base import set_free_pose
from abc_core.sim.tasks.handover import RADIUS, Handover


@pytest.fixture(scope="module")
def handover():
    task = Handover()
    return task, task.make_station()


def seed_with_first(task, station, want: str) -> int:
    for seed in range(20):
        task.reset(station, seed, HOME)
        if task.first == want:
            return seed
    raise AssertionError(f"no seed in 0..19 starts the baton on the {want} side")


def run(task, station, driver, until: str | None = None):
    """Step the expert; with `until`, stop before the first step with that label."""
    labels = []
    for action, label in demonstrate(task, driver):
        if label == until:
            return labels
        station.step(action)
        task.observe(station)
        labels.append(label)
    return labels


def test_placement_is_seeded_the_baton_on_one_side_and_the_zone_on_the_other(handover):
    task, station = handover
    task.reset(station, seed=3, joints14=HOME)
    start, zone = task.baton(station)[0], task.zone_centre(station)
    task.reset(station, seed=3, joints14=HOME)
    assert np.allclose(start, task.baton(station)[0]) and np.allclose(zone, task.zone_centre(station))
    sides = set()
    for seed in range(8):
        task.reset(station, seed, HOME)
        settle(task, station)
        centre, axis = task.baton(station)
        assert abs(task.lowest_point(station)) < 0.002 and abs(axis[2]) < 0.01  # lying at rest
        left = centre[1] > CENTRE_Y
        assert left == (task.first == "left") and (task.zone_centre(station)[1] > CENTRE_Y) != left
        sides.add(task.first)
        r = task.rubric(station)
        assert (r.score, r.max_score) == (0, 3)
    assert sides == {"left", "right"}  # the seed picks the side


def test_a_baton_put_in_the_zone_by_hand_scores_only_placed(handover):
    task, station = handover
    task.reset(station, seed=0, joints14=HOME)
    x, y = task.zone_centre(station)
    set_free_pose(station, "baton", [x + 0.05, y, RADIUS + 0.001], [np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0])
    settle(task, station)
    assert task.rubric(station).items == {"picked up by the first arm": 0, "held by the second arm alone": 0,
                                          "placed in the zone": 1}
    set_free_pose(station, "baton", [x + 0.09, y, RADIUS + 0.001], [np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0])
    settle(task, station)
    assert task.rubric(station).score == 0  # its centre outside the zone


def test_a_baton_let_go_of_at_the_handover_scores_only_picked_up(handover):
    task, station = handover
    task.reset(station, seed=0, joints14=HOME)
    driver = Driver(station, style("careful"), np.random.default_rng(0))
    run(task, station, driver, until="reach for handover")
    for action, _ in driver.move("release", 0.4, grip={task.first: 1.0}):
        station.step(action)
        task.observe(station)
    settle(task, station, 1.5, driver.command)
    assert task.rubric(station).items == {"picked up by the first arm": 1, "held by the second arm alone": 0,
                                          "placed in the zone": 0}


def test_a_baton_held_by_both_hands_is_not_yet_handed_over(handover):
    task, station = handover
    task.reset(station, seed=0, joints14=HOME)
    driver = Driver(station, style("careful"), np.random.default_rng(0))
    run(task, station, driver, until="hand over")  # the second hand has closed, the first still holds it
    assert task.rubric(station).items["held by the second arm alone"] == 0
    for action, _ in driver.move("hand over", 0.4, grip={task.first: 1.0}):
        station.step(action)
        task.observe(station)
    settle(task, station, 0.5, driver.command)
    assert task.rubric(station).items["held by the second arm alone"] == 1


@pytest.mark.parametrize("name, first", [("careful", "right"), ("fast", "left"), ("sloppy", "right"),
                                         ("careful", "left")])
def test_the_expert_hands_the_baton_over_and_puts_it_in_the_zone(handover, name, first):
    task, station = handover
    seed = seed_with_first(task, station, first)
    task.reset(station, seed, HOME)
    driver = Driver(station, style(name), np.random.default_rng(seed))
    labels = set(run(task, station, driver))
    settle(task, station, 0.5, driver.command)
    r = task.rubric(station)
    assert r.strict_success, r.items
    assert {"reach baton", "grasp", "lift", "move to handover", "reach for handover", "take over", "hand over",
            "move baton over place", "place", "release", "return home"} <= labels
    assert np.allclose(driver.command, HOME)


def test_handover_demos_go_through_prepare_data(workspace, tmp_path, prefect_harness):
    rows, labels, _ = demos_through_prepare_data(workspace, tmp_path / "sim", "handover")
    assert rows == [("handover-seed00000", "op-careful", "indexed"), ("handover-seed00001", "op-fast", "indexed")]
    assert {"reach baton", "move to handover", "take over", "hand over", "place", "release"} <= labels
