"""The spell task: letter blocks (the word's and distractors) drawn with their letters, slots on a mat, a rubric
scored from real physics (in its slot, let go of; the word complete and aligned), its demonstrator in every style
and for other words, and its demonstrations through the data pipeline."""

import numpy as np
import pytest
from conftest import demonstrate_on, demos_through_prepare_data, seeded_placement, settle

from abc_core.sim.env import make_env
from abc_core.sim.experts.base import HOME
from abc_core.sim.station import CENTRE_Y, TABLE_TOP
from abc_core.sim.tasks.base import set_free_pose
from abc_core.sim.tasks.spell import BLOCK, SLOT, Spell, glyph, rectangles


@pytest.fixture(scope="module")
def spell():
    task = Spell()
    return task, task.make_station()


def yawed(angle):
    return [np.cos(angle / 2), 0, 0, np.sin(angle / 2)]


def test_the_word_variant_sets_the_letters_prompt_and_slots():
    task = Spell("Robot")
    assert task.word == "robot" and task.letters == "robotac" and task.prompt == 'spell "robot" with the letter blocks'
    assert Spell().letters == "abcde"
    assert task.slot_centre(0)[1] > CENTRE_Y > task.slot_centre(4)[1]
    assert task.slot_centre(0)[1] - task.slot_centre(1)[1] == pytest.approx(SLOT)
    for bad in ("a", "toolong", "ab1"):
        with pytest.raises(ValueError, match="expected 2 to 5 letters"):
            Spell(bad)


def test_letters_are_drawn_as_rectangles_covering_exactly_their_pixels():
    for letter in "abcdeoz":
        pixels = glyph(letter)
        drawn = np.zeros_like(pixels)
        for r, c, h, w in rectangles(pixels):
            assert not drawn[r: r + h, c: c + w].any()  # no overlaps
            drawn[r: r + h, c: c + w] = True
        assert np.array_equal(drawn, pixels) and 0.2 < pixels.mean() < 0.8
    assert not np.array_equal(glyph("b"), glyph("d"))
    # the letters are there for the cameras: drawn geoms, no contacts
    task = Spell()
    station = task.make_station()
    model = station.model
    block = model.body("block0").id
    geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] == block]
    assert len(geoms) > 5 and sum(model.geom_contype[g] != 0 for g in geoms) == 1


def test_placement_is_seeded_and_the_blocks_rest_face_up_apart(spell):
    task, station = spell
    first = seeded_placement(task, station, lambda s: np.array([task.block(s, i)[0] for i in range(5)]))
    task.reset(station, seed=3, joints14=HOME)
    settle(task, station)
    for i in range(5):
        centre, frame = task.block(station, i)
        assert frame[2, 2] > 0.999 and abs(centre[2] - BLOCK / 2) < 0.002 and np.allclose(centre, first[i], atol=2e-3)
        assert abs(np.degrees(task.yaw(station, i))) <= 40
    r = task.rubric(station)
    assert (r.score, r.max_score) == (0, 4)


def test_blocks_set_by_hand_score_their_slots_and_the_word_only_aligned(spell):
    task, station = spell
    task.reset(station, seed=0, joints14=HOME)
    z = TABLE_TOP + BLOCK / 2 + 0.0005
    set_free_pose(station, "block0", [*task.slot_centre(0), z])
    set_free_pose(station, "block1", [*task.slot_centre(2), z])  # B in C's slot: no
    set_free_pose(station, "block3", [*task.slot_centre(1), z])  # the distractor D in B's slot: no
    settle(task, station)
    r = task.rubric(station)
    assert r.items == {"A in place 1": 1, "B in place 2": 0, "C in place 3": 0, "word complete and aligned": 0}
    set_free_pose(station, "block3", [0.3, CENTRE_Y + 0.3, z])
    set_free_pose(station, "block1", [*task.slot_centre(1), z], yawed(np.radians(35)))  # in place, turned
    set_free_pose(station, "block2", [*(task.slot_centre(2) + [0.015, 0]), z])  # in place, out of the row
    settle(task, station)
    r = task.rubric(station)
    assert r.score == 3 and r.items["word complete and aligned"] == 0
    set_free_pose(station, "block1", [*task.slot_centre(1), z])
    settle(task, station)
    assert task.rubric(station).items["word complete and aligned"] == 0  # C still out of the row
    set_free_pose(station, "block2", [*task.slot_centre(2), z])
    settle(task, station)
    assert task.rubric(station).strict_success
    # face down is not a letter in its place
    set_free_pose(station, "block2", [*task.slot_centre(2), z], [0, 1, 0, 0])
    settle(task, station)
    assert task.rubric(station).items["C in place 3"] == 0


@pytest.mark.parametrize("name", ["careful", "fast", "sloppy"])
def test_the_expert_spells_the_word(spell, name):
    task, station = spell
    labels, steps, driver = demonstrate_on(task, station, 0, name)
    r = task.rubric(station)
    assert r.strict_success, r.items
    assert steps / 30 < task.time_limit_s
    assert {"reach block", "grasp", "lift", "move block over place", "place", "release", "return home"} <= labels
    assert np.allclose(driver.command, HOME)


def test_the_expert_spells_another_word_through_the_env():
    from abc_core.sim.demos import run_expert

    env = make_env("spell", render=False, word="ox")
    info = None
    for step in run_expert(env, "careful", 1):
        info = step[3]
    assert info.rubric.strict_success and set(info.rubric.items) == {"O in place 1", "X in place 2",
                                                                     "word complete and aligned"}


def test_spell_demos_go_through_prepare_data(workspace, tmp_path, prefect_harness):
    rows, labels, catalog = demos_through_prepare_data(workspace, tmp_path / "sim", "spell", {"word": "ab"})
    assert rows == [("spell-wordab-seed00000", "op-careful", "indexed"),
                    ("spell-wordab-seed00001", "op-fast", "indexed")]
    assert {"reach block", "grasp", "lift", "move block over place", "place", "release"} <= labels
    _, prompts = catalog.query("SELECT DISTINCT prompt FROM episodes")
    assert prompts == [('spell "ab" with the letter blocks',)]
