"""The chess task: pieces beside a board, a rubric scored from real physics (upright on a home square of its kind,
let go of), its demonstrator in every style, and its demonstrations through the data pipeline."""

import numpy as np
import pytest
from conftest import demonstrate_on, demos_through_prepare_data, seeded_placement, settle

from abc_core.sim.experts.base import HOME
from abc_core.sim.station import CENTRE_Y
from abc_core.sim.tasks import make_task
from abc_core.sim.tasks.base import set_free_pose
from abc_core.sim.tasks.chess import BOARD_TOP, SQUARE, Chess, square_centre


@pytest.fixture(scope="module")
def chess():
    task = Chess()
    return task, task.make_station()


def bases(task, station):
    return np.array([task.piece(station, i)[0] for i in range(task.pieces)])


def test_the_variant_sets_up_the_back_rank_from_the_corners():
    assert [Chess(8).kind(i) for i in range(8)] == ["rook", "rook", "knight", "knight", "bishop", "bishop", "queen",
                                                     "king"]
    assert Chess().files == "ahbg" and Chess(1).files == "a"
    assert make_task("chess", pieces=2).rubric  # registered, with its variant
    with pytest.raises(ValueError, match="expected 1 to 8"):
        Chess(9)
    # a1 is on the left arm's side of the board, h1 on the right's; rank 1 nearest the robot
    assert square_centre("a")[1] > CENTRE_Y > square_centre("h")[1]
    assert square_centre("a", 2)[0] - square_centre("a")[0] == pytest.approx(SQUARE)


def test_placement_is_seeded_and_the_pieces_stand_beside_the_board_at_rest(chess):
    task, station = chess
    first = seeded_placement(task, station, lambda s: bases(task, s))
    task.reset(station, seed=3, joints14=HOME)
    settle(task, station)
    assert np.allclose(bases(task, station)[:, :2], first[:, :2], atol=0.002)  # nothing slid or fell
    for i in range(task.pieces):
        base, axis = task.piece(station, i)
        assert axis[2] > 0.999 and abs(base[2]) < 0.002  # upright on the table
        assert (base[1] > CENTRE_Y) == (task.arm(i) == "left")  # on the side of its home square
        assert abs(base[1] - CENTRE_Y) > 4 * SQUARE  # off the board
    r = task.rubric(station)
    assert (r.score, r.max_score, r.strict_success) == (0, 4, False)


def test_pieces_set_by_hand_score_only_upright_on_a_square_of_their_kind(chess):
    task, station = chess
    task.reset(station, seed=0, joints14=HOME)
    rook_a, rook_h, knight_b, knight_g = range(4)
    set_free_pose(station, f"piece{rook_a}", [*square_centre("h"), BOARD_TOP])  # the other rook's square counts
    set_free_pose(station, f"piece{rook_h}", [*square_centre("a"), BOARD_TOP])
    set_free_pose(station, f"piece{knight_b}", [*square_centre("c"), BOARD_TOP])  # a bishop's square: no
    lying = [np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0]
    set_free_pose(station, f"piece{knight_g}", [*square_centre("g"), BOARD_TOP + 0.012], lying)  # fallen over: no
    settle(task, station)
    r = task.rubric(station)
    assert r.items == {"rook for a1 placed": 1, "rook for h1 placed": 1, "knight for b1 placed": 0,
                       "knight for g1 placed": 0}
    set_free_pose(station, f"piece{knight_b}", [*(square_centre("b") + [0, 0.4 * SQUARE]), BOARD_TOP])  # in b1
    set_free_pose(station, f"piece{knight_g}", [*(square_centre("g") + [0.6 * SQUARE, 0]), BOARD_TOP])  # on g2
    settle(task, station)
    r = task.rubric(station)
    assert r.items["knight for b1 placed"] == 1 and r.items["knight for g1 placed"] == 0 and r.score == 3
    set_free_pose(station, f"piece{knight_g}", [*square_centre("g"), BOARD_TOP])
    settle(task, station)
    assert task.rubric(station).strict_success


@pytest.mark.parametrize("name", ["careful", "fast", "sloppy"])
def test_the_expert_sets_up_the_pieces(chess, name):
    task, station = chess
    labels, steps, driver = demonstrate_on(task, station, 0, name)
    r = task.rubric(station)
    assert r.strict_success, r.items
    assert steps / 30 < task.time_limit_s
    assert {"reach piece", "grasp", "lift", "move piece over place", "place", "release", "return home"} <= labels
    assert np.allclose(driver.command, HOME)


def test_chess_demos_go_through_prepare_data(workspace, tmp_path, prefect_harness):
    rows, labels, catalog = demos_through_prepare_data(workspace, tmp_path / "sim", "chess", {"pieces": 1})
    assert rows == [("chess-pieces1-seed00000", "op-careful", "indexed"),
                    ("chess-pieces1-seed00001", "op-fast", "indexed")]
    assert catalog.query("SELECT DISTINCT task FROM episodes")[1] == [("chess",)]
    assert {"reach piece", "grasp", "lift", "move piece over place", "place", "release"} <= labels
