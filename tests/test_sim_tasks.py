"""Sim tasks: seeded placement and rubrics scored from real MuJoCo states."""

import numpy as np
import pytest

from abc_core.sim.station import CENTRE_Y
from abc_core.sim.tasks import TASKS, make_task
from abc_core.sim.tasks.base import set_free_pose
from abc_core.sim.tasks.bottles import BIN_CENTRE

HOME = np.r_[0.0, 0.6, 0.6, 0.0, 0.0, 0.0, 1.0, 0.0, 0.6, 0.6, 0.0, 0.0, 0.0, 1.0]


@pytest.fixture(scope="module")
def bottles():
    task = make_task("bottles", bottles=6)
    return task, task.make_station()


def settle(station, seconds=1.0):
    for _ in range(int(seconds * 30)):
        station.step(HOME)


def test_placement_is_seeded_and_stays_on_the_table(bottles):
    task, station = bottles
    task.reset(station, seed=3, joints14=HOME)
    first = np.array([station.data.body(f"bottle{i}").xpos for i in range(6)])
    task.reset(station, seed=3, joints14=HOME)
    assert np.allclose(first, [station.data.body(f"bottle{i}").xpos for i in range(6)])
    task.reset(station, seed=4, joints14=HOME)
    assert not np.allclose(first, [station.data.body(f"bottle{i}").xpos for i in range(6)])
    settle(station)
    after = np.array([station.data.body(f"bottle{i}").xpos for i in range(6)])
    assert np.all(after[:, 2] > 0.0) and np.all(after[:, 2] < 0.05)  # resting on the table, not fallen through
    r = task.rubric(station)
    assert (r.score, r.max_score, r.progress, r.strict_success) == (0, 6, 0.0, False)


def test_bottles_dropped_into_the_bin_score(bottles):
    task, station = bottles
    task.reset(station, seed=0, joints14=HOME)
    for i in range(4):  # drop four of them in from above the bin; physics decides where they land
        set_free_pose(station, f"bottle{i}", [BIN_CENTRE[0] + 0.03 * (i % 2), BIN_CENTRE[1] - 0.06 + 0.04 * i, 0.2])
    settle(station, 1.5)
    r = task.rubric(station)
    assert r.score == 4 and r.progress == pytest.approx(4 / 6) and not r.strict_success
    assert [v for k, v in sorted(r.items.items())] == [1, 1, 1, 1, 0, 0]


def test_one_bottle_variant_and_registry():
    task = make_task("bottles", bottles=1)
    station = task.make_station()
    task.reset(station, seed=1, joints14=HOME)
    set_free_pose(station, "bottle0", [BIN_CENTRE[0], BIN_CENTRE[1], 0.2])
    settle(station, 1.5)
    assert task.rubric(station).strict_success
    assert set(TASKS) == {"bottles", "mugs", "dishrack", "chess", "spell", "handover", "sweep", "markers_drawer",
                          "hang_mug", "pour_beads"}  # ABC-Sim's ten
    with pytest.raises(ValueError, match="unknown sim task 'juggle'; available: bottles"):
        make_task("juggle")


def test_with_one_bottle_the_seed_decides_which_arm_it_is_for():
    task = make_task("bottles", bottles=1)
    station = task.make_station()
    sides = set()
    for seed in range(12):
        task.reset(station, seed=seed, joints14=HOME)
        sides.add(bool(station.data.body("bottle0").xpos[1] > CENTRE_Y))  # left of the centre line: the left arm
    assert sides == {True, False}
