"""The sweep task: light paper scraps in front of a marked area, a rubric scored from real physics (each scrap lying
in the area), its demonstrator (strokes of the closed hand's pads) in every style, and its demonstrations through
the data pipeline."""

import numpy as np
import pytest
from conftest import demonstrate_on, demos_through_prepare_data, seeded_placement, settle

from abc_core.sim.experts.base import HOME
from abc_core.sim.station import CENTRE_Y
from abc_core.sim.tasks.base import set_free_pose
from abc_core.sim.tasks.sweep import AREA_CENTRE, AREA_HALF, SCRAP_HALF, Sweep


@pytest.fixture(scope="module")
def sweep():
    task = Sweep()
    return task, task.make_station()


def scraps(task, station):
    return np.array([task.scrap(station, i) for i in range(task.scraps)])


def test_placement_is_seeded_and_the_scraps_lie_flat_in_front_of_the_area(sweep):
    task, station = sweep
    first = seeded_placement(task, station, lambda s: scraps(task, s))
    task.reset(station, seed=3, joints14=HOME)
    settle(task, station)
    now = scraps(task, station)
    assert np.allclose(now[:, :2], first[:, :2], atol=1e-3) and np.allclose(now[:, 2], SCRAP_HALF[2], atol=5e-4)
    assert (now[:, 0] < AREA_CENTRE[0] - AREA_HALF[0]).all()  # all in front of the area
    assert [y > CENTRE_Y for y in now[:, 1]] == [task.arm(i) == "left" for i in range(task.scraps)]
    r = task.rubric(station)
    assert (r.score, r.max_score) == (0, 4)
    with pytest.raises(ValueError, match="expected 1 to 8"):
        Sweep(9)
    assert Sweep(8).rubric(Sweep(8).make_station()).max_score == 8


def test_scraps_put_by_hand_score_only_inside_the_area(sweep):
    task, station = sweep
    task.reset(station, seed=0, joints14=HOME)
    x, y = AREA_CENTRE
    z = SCRAP_HALF[2] + 0.0005
    set_free_pose(station, "scrap0", [x, y + 0.1, z])
    set_free_pose(station, "scrap1", [x - AREA_HALF[0] + 0.01, y - 0.1, z])  # just inside the near edge
    set_free_pose(station, "scrap2", [x - AREA_HALF[0] - 0.01, y, z])  # just in front of it
    settle(task, station)
    assert task.rubric(station).items == {"scrap0 in the area": 1, "scrap1 in the area": 1, "scrap2 in the area": 0,
                                          "scrap3 in the area": 0}
    set_free_pose(station, "scrap2", [x, y, 0.2])  # held up over the area is not in it
    station.step(HOME)
    assert task.rubric(station).items["scrap2 in the area"] == 0


@pytest.mark.parametrize("name", ["careful", "fast", "sloppy"])
def test_the_expert_sweeps_every_scrap_into_the_area(sweep, name):
    task, station = sweep
    labels, steps, driver = demonstrate_on(task, station, 0, name)
    r = task.rubric(station)
    assert r.strict_success, r.items
    assert steps / 30 < task.time_limit_s
    assert {"reach scrap", "lower", "sweep", "retreat", "return home"} <= labels
    assert np.allclose(driver.command, HOME)


def test_sweep_demos_go_through_prepare_data(workspace, tmp_path, prefect_harness):
    rows, labels, _ = demos_through_prepare_data(workspace, tmp_path / "sim", "sweep", {"scraps": 2})
    assert rows == [("sweep-scraps2-seed00000", "op-careful", "indexed"),
                    ("sweep-scraps2-seed00001", "op-fast", "indexed")]
    assert {"reach scrap", "lower", "sweep", "retreat"} <= labels
