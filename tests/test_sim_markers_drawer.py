"""The markers_drawer task: a chest of three drawers on slide joints and markers beside it, a rubric scored from real
physics (the drawer drawn out, markers lying inside it, the drawer shut again), its demonstrator in every style and
drawer variant, and its demonstrations through the data pipeline."""

import mujoco
import numpy as np
import pytest
from conftest import demonstrate_on, demos_through_prepare_data, seeded_placement, settle

from abc_core.sim.experts.base import HOME
from abc_core.sim.station import CENTRE_Y
from abc_core.sim.tasks.base import set_free_pose
from abc_core.sim.tasks.markers_drawer import CHEST_HALF, DRAWERS, FRONT_X, MARKER_HALF, TRAVEL, MarkersDrawer


@pytest.fixture(scope="module")
def drawer():
    task = MarkersDrawer()
    return task, task.make_station()


def markers(task, station):
    return np.array([task.marker(station, i)[0] for i in range(task.markers)])


def set_opening(station, drawer: str, opening: float) -> None:
    station.data.qpos[station.model.joint(f"{drawer}_drawer").qposadr[0]] = opening
    mujoco.mj_forward(station.model, station.data)


def push(task, station, force: float, seconds: float) -> None:
    """Push the task's drawer along its slide (positive: out of the chest) with a steady force, as a hand would."""
    dof = station.model.joint(f"{task.drawer}_drawer").dofadr[0]
    station.data.qfrc_applied[dof] = force
    settle(task, station, seconds)
    station.data.qfrc_applied[dof] = 0


def test_variants_name_the_drawer_in_the_prompt_and_check_their_options():
    assert MarkersDrawer().prompt == "put the markers in the top drawer"
    assert MarkersDrawer("bottom", 4).prompt == "put the markers in the bottom drawer"
    with pytest.raises(ValueError, match="expected one of top, middle, bottom"):
        MarkersDrawer("attic")
    with pytest.raises(ValueError, match="expected 1 to 4"):
        MarkersDrawer(markers=5)


def test_placement_is_seeded_at_rest_beside_the_shut_chest(drawer):
    task, station = drawer
    first = seeded_placement(task, station, lambda s: markers(task, s))
    task.reset(station, seed=3, joints14=HOME)
    settle(task, station)
    now = markers(task, station)
    assert np.allclose(now[:, :2], first[:, :2], atol=1e-3) and np.allclose(now[:, 2], MARKER_HALF, atol=5e-4)
    assert [y > CENTRE_Y for y in now[:, 1]] == [task.arm(i) == "left" for i in range(task.markers)]
    assert (abs(now[:, 1] - CENTRE_Y) > CHEST_HALF[1]).all()  # beside the chest, clear of a drawn-out drawer
    assert all(abs(task.opening(station, d)) < 1e-3 for d in DRAWERS)  # every drawer shut and staying shut
    r = task.rubric(station)
    assert (r.score, r.max_score) == (0, 4) and r.items["drawer closed"] == 0  # shut, but never opened


def test_the_drawers_slide_out_to_their_travel_and_keep_what_is_put_in_them(drawer):
    task, station = drawer
    task.reset(station, seed=0, joints14=HOME)
    push(task, station, 20.0, 1.0)
    assert task.opening(station) == pytest.approx(TRAVEL, abs=2e-3)  # stopped by the slide's end
    assert task.opening(station, "middle") < 1e-3  # the others stay shut
    push(task, station, -20.0, 1.0)
    assert task.opening(station) < 1e-3


def test_each_rubric_item_is_reached_by_hand(drawer):
    task, station = drawer
    task.reset(station, seed=0, joints14=HOME)
    set_opening(station, "middle", 0.12)  # the wrong drawer opened counts for nothing
    settle(task, station, 0.3)
    assert task.rubric(station).score == 0
    set_opening(station, "middle", 0.0)
    set_opening(station, task.drawer, 0.12)
    settle(task, station, 0.3)
    assert task.rubric(station).items["drawer opened"] == 1
    floor = station.data.body(f"{task.drawer}_drawer").xpos
    inside = [floor[0] - 0.06, floor[1] + 0.08, floor[2] + MARKER_HALF + 0.002]
    set_free_pose(station, "marker0", inside, [np.sqrt(0.5), 0, 0, np.sqrt(0.5)])  # lying across the drawer
    set_free_pose(station, "marker1", [FRONT_X - 0.2, CENTRE_Y - 0.02, 0.3])  # held up over the drawer: not in it
    station.step(HOME)
    assert task.rubric(station).items == {"drawer opened": 1, "marker0 in the drawer": 1, "marker1 in the drawer": 0,
                                          "drawer closed": 0}
    set_free_pose(station, "marker1", [floor[0] - 0.06, floor[1] - 0.08, floor[2] + MARKER_HALF + 0.002],
                  [np.sqrt(0.5), 0, 0, np.sqrt(0.5)])
    settle(task, station, 0.5)
    push(task, station, -15.0, 1.5)  # shut with the markers in it: they ride in with the drawer
    settle(task, station, 0.5)
    r = task.rubric(station)
    assert r.strict_success, r.items
    assert (markers(task, station)[:, 0] > FRONT_X).all()  # inside the chest now


@pytest.mark.parametrize("name", ["careful", "fast", "sloppy"])
def test_the_expert_opens_fills_and_shuts_the_drawer(drawer, name):
    task, station = drawer
    labels, steps, driver = demonstrate_on(task, station, 0, name)
    r = task.rubric(station)
    assert r.strict_success, r.items
    assert steps / 30 < task.time_limit_s
    assert {"reach handle", "grasp handle", "pull drawer open", "reach marker", "place", "push drawer shut",
            "return home"} <= labels
    assert np.allclose(driver.command, HOME)


@pytest.mark.parametrize("which", ["middle", "bottom"])
def test_the_expert_works_the_lower_drawers(which):
    task = MarkersDrawer(which)
    station = task.make_station()
    demonstrate_on(task, station, 1, "careful")
    r = task.rubric(station)
    assert r.strict_success, r.items
    assert all(task.opening(station, d) < 0.01 for d in DRAWERS)


def test_markers_drawer_demos_go_through_prepare_data(workspace, tmp_path, prefect_harness):
    options = {"drawer": "bottom", "markers": 1}
    rows, labels, _ = demos_through_prepare_data(workspace, tmp_path / "sim", "markers_drawer", options)
    assert rows == [("markers_drawer-drawerbottom-markers1-seed00000", "op-careful", "indexed"),
                    ("markers_drawer-drawerbottom-markers1-seed00001", "op-fast", "indexed")]
    assert {"pull drawer open", "reach marker", "push drawer shut"} <= labels
