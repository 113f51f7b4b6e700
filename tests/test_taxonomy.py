"""The task taxonomy: the paper's seven categories, canonical tasks over grammatical variants, user merges,
separations and categories, the editable task map, and the edit log."""

import csv
import shutil
from datetime import datetime

import pytest

import catalog.db
from catalog import Catalog
from catalog.db import EpisodeRow
from catalog.task_names import task_key
from catalog.taxonomy import TaxonomyError

PAPER = ["Pick-and-Place", "Fine Pick-and-Place", "Folding", "Insertion/Ejection", "Tool Use", "Sorting",
         "Tying/Untying"]


def ingest(c: Catalog, i: int, task: str, seconds: float = 3600.0, category: str | None = None) -> None:
    c.record_ingested(EpisodeRow("ds", f"e{i}", task, "op-0", task, datetime(2026, 1, 1), seconds,
                                 int(seconds * 30), f"file:///data/e{i}", "recorder"), category=category)


@pytest.fixture
def cat(tmp_path, monkeypatch):
    monkeypatch.setenv("ABC_USER", "curator")
    c = Catalog(tmp_path / "catalog.duckdb")
    c.ensure_dataset("ds", "recorder", "file:///data")
    return c


def test_the_papers_seven_categories(cat):
    assert [r["title"] for r in cat.rows("SELECT title FROM task_categories ORDER BY title")] == sorted(PAPER)


def test_normal_form_of_the_papers_example():
    assert task_key("sorting legos into containers") == task_key("Sort the legos into the containers.")
    assert task_key("fold_the_towel") == task_key("Folding towels") != task_key("fold the shirt")
    assert task_key("put the cup in the rack") != task_key("take the cup out of the rack")


def test_variants_count_as_one_task_and_keep_their_text(cat):
    ingest(cat, 0, "sorting legos into containers", 3600, category="sorting")
    ingest(cat, 1, "sort the legos into the containers", 1800)
    ingest(cat, 2, "fold the towel", 7200, category="folding")
    assert cat.rows("SELECT task, category, variants, episodes, hours FROM hours_by_task") == [
        {"task": "fold the towel", "category": "folding", "variants": 1, "episodes": 1, "hours": 2.0},
        {"task": "sorting legos into containers", "category": "sorting", "variants": 2, "episodes": 2,
         "hours": 1.5}]
    assert [(r["category"], r["title"], r["tasks"]) for r in cat.rows("SELECT * FROM hours_by_category")] == [
        ("folding", "Folding", 1), ("sorting", "Sorting", 1)]
    assert [r["task"] for r in cat.episodes("ds")] == ["sorting legos into containers",
                                                       "sort the legos into the containers", "fold the towel"]
    merged = cat.rows("SELECT variant, merged_by FROM task_variants WHERE variant LIKE 'sort %'")
    assert merged == [{"variant": "sort the legos into the containers", "merged_by": "normaliser"}]
    picked = cat.select_episodes("canonical_task = 'sorting legos into containers'")
    assert picked == [] and cat.rows("SELECT count(*) AS n FROM usable_episodes WHERE canonical_task = "
                                     "'sorting legos into containers'") == [{"n": 2}]  # none indexed yet


def test_separate_merge_and_categorize_are_logged_and_kept(cat):
    ingest(cat, 0, "sorting legos into containers", category="sorting")
    ingest(cat, 1, "sort the legos into the containers")
    cat.separate_task("sort the legos into the containers")
    ingest(cat, 2, "sort the legos into the containers")  # a rerun does not merge it again
    assert cat.proposed_merges() == []
    assert cat.rows("SELECT task, category FROM hours_by_task ORDER BY task") == [
        {"task": "sort the legos into the containers", "category": "sorting"},
        {"task": "sorting legos into containers", "category": "sorting"}]
    ingest(cat, 3, "tidy the desk", category="pick-and-place")
    assert cat.merge_tasks(["tidy the desk"], into="sort the legos into the containers") == \
        "sort the legos into the containers"
    assert cat.categorize("tidy the desk", "fine-pick-and-place") == "sort the legos into the containers"
    edits = cat.rows("SELECT kind, target, applied_by FROM edits ORDER BY edit_id")
    assert edits == [{"kind": "separate-task", "target": "sort the legos into the containers", "applied_by": "curator"},
                     {"kind": "merge-tasks", "target": "sort the legos into the containers", "applied_by": "curator"},
                     {"kind": "categorize", "target": "sort the legos into the containers", "applied_by": "curator"}]
    by_task = {r["task"]: (r["category"], r["episodes"]) for r in cat.view("hours_by_task")}
    assert by_task == {"sort the legos into the containers": ("fine-pick-and-place", 3),
                       "sorting legos into containers": ("sorting", 1)}


def test_bad_edits_name_what_was_expected(cat):
    ingest(cat, 0, "sorting legos into containers")
    with pytest.raises(TaxonomyError, match="unknown task category 'articulated': expected one of fine-pick"):
        cat.categorize("sorting legos into containers", "articulated")
    with pytest.raises(TaxonomyError, match="no task 'sort legos' in the catalog"):
        cat.merge_tasks(["sort legos"], into="sorting legos into containers")
    with pytest.raises(TaxonomyError, match="same normal form: 'sorting legos into containers'"):
        cat.categorize("Sort the legos into the containers", "sorting")
    with pytest.raises(TaxonomyError, match="already a task of its own"):
        cat.separate_task("sorting legos into containers")
    with pytest.raises(TaxonomyError, match="unknown task category 'handover'"):
        ingest(cat, 1, "hand it over", category="handover")
    assert cat.rows("SELECT count(*) AS n FROM edits") == [{"n": 0}]
    assert [r["episode_id"] for r in cat.episodes("ds")] == ["e0"]


def test_proposed_merges_of_tasks_from_before_the_normaliser(cat):
    ingest(cat, 0, "stack the cups", category="pick-and-place")
    ingest(cat, 1, "stacking cups")
    with cat.writer() as con:  # as a catalog from before the taxonomy migration has them: each its own task
        con.execute("UPDATE tasks SET canonical = name, merged_by = NULL")
    assert cat.proposed_merges() == [{"key": "stack cup", "into": "stack the cups", "variants": ["stacking cups"]}]
    cat.apply_proposed_merges()
    assert cat.rows("SELECT task, variants FROM hours_by_task") == [{"task": "stack the cups", "variants": 2}]
    assert cat.rows("SELECT applied_by FROM edits") == [{"applied_by": "normaliser"}]


def read_map(path):
    with path.open() as f:
        return list(csv.DictReader(f))


def write_map(path, rows):
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, ["task", "canonical", "category"])
        w.writeheader()
        w.writerows(rows)


def test_task_map_round_trip(cat, tmp_path):
    ingest(cat, 0, "sorting legos into containers", category="sorting")
    ingest(cat, 1, "sort the legos into the containers")
    ingest(cat, 2, "fold the towel")
    path = tmp_path / "tasks.csv"
    assert cat.write_task_map(path) == 3
    rows = read_map(path)
    assert rows == [
        {"task": "fold the towel", "canonical": "fold the towel", "category": ""},
        {"task": "sort the legos into the containers", "canonical": "sorting legos into containers",
         "category": "sorting"},
        {"task": "sorting legos into containers", "canonical": "sorting legos into containers",
         "category": "sorting"}]
    rows[0]["category"] = "folding"
    rows[1]["canonical"], rows[1]["category"] = "", "tool-use"  # its own task again, in another category
    write_map(path, rows)
    assert cat.read_task_map(path) == {"merged": 0, "separated": 1, "categorized": 2}
    assert {r["task"]: r["category"] for r in cat.view("hours_by_task")} == {
        "fold the towel": "folding", "sort the legos into the containers": "tool-use",
        "sorting legos into containers": "sorting"}
    assert cat.read_task_map(path) == {"merged": 0, "separated": 0, "categorized": 0}  # idempotent
    rows[0]["canonical"] = "sorting legos into containers"  # only the canonical cell edited: the category cell
    write_map(path, rows)  # still says the old task's, folding, and the new task's own row keeps "sorting"
    assert cat.read_task_map(path) == {"merged": 1, "separated": 0, "categorized": 0}
    assert cat.rows("SELECT count(*) AS n FROM hours_by_task") == [{"n": 2}]


def test_a_bad_task_map_applies_nothing(cat, tmp_path):
    ingest(cat, 0, "sorting legos into containers", category="sorting")
    ingest(cat, 1, "fold the towel", category="folding")
    path = tmp_path / "tasks.csv"
    cat.write_task_map(path)
    before = cat.task_variants()
    bad = [({"task": "fold the towel", "canonical": "", "category": "origami"}, "unknown category 'origami'"),
           ({"task": "fold a towel!", "canonical": "", "category": "folding"}, "line 2: no task 'fold a towel!'"),
           ({"task": "fold the towel", "canonical": "fold towels", "category": "folding"},
            "line 2: no task 'fold towels' in the catalog to count 'fold the towel' as"),
           ({"task": "sorting legos into containers", "canonical": "", "category": "folding"},
            "lines 2 and 3: task 'sorting legos into containers' twice")]
    for row, message in bad:
        write_map(path, [row, {"task": "sorting legos into containers", "canonical": "", "category": "sorting"}])
        with pytest.raises(TaxonomyError, match=message):
            cat.read_task_map(path)
    write_map(path, [{"task": "fold the towel", "canonical": "", "category": "folding"},
                     {"task": "sorting legos into containers", "canonical": "", "category": "sorting"},
                     {"task": "sorting legos into containers", "canonical": "", "category": "tool-use"}])
    with pytest.raises(TaxonomyError, match="lines 3 and 4"):
        cat.read_task_map(path)
    write_map(path, [{"task": "sorting legos into containers", "canonical": "fold the towel", "category": ""},
                     {"task": "fold the towel", "canonical": "sorting legos into containers", "category": ""}])
    with pytest.raises(TaxonomyError, match="a task counts as a task of its own"):
        cat.read_task_map(path)
    path.write_text("name,category\nx,y\n")
    with pytest.raises(TaxonomyError, match="expected \\['task', 'canonical', 'category'\\]"):
        cat.read_task_map(path)
    assert cat.task_variants() == before and cat.rows("SELECT count(*) AS n FROM edits") == [{"n": 0}]


def test_an_older_catalog_moves_to_the_papers_taxonomy(tmp_path, monkeypatch):
    old = tmp_path / "migrations"
    old.mkdir()
    for f in sorted(catalog.db.MIGRATIONS.glob("*.sql"))[:4]:
        shutil.copy(f, old / f.name)
    monkeypatch.setattr(catalog.db, "MIGRATIONS", old)
    c = Catalog(tmp_path / "catalog.duckdb")
    with c.writer() as con:
        con.execute("INSERT INTO tasks (name, category) VALUES ('flip the mug', 'articulated'), "
                    "('plates into rack', 'insertion'), ('flipping mugs', 'articulated'), ('fold', 'folding')")
    monkeypatch.undo()
    assert c.migrate()[0] == 5
    assert c.rows("SELECT name, category, canonical FROM tasks ORDER BY name") == [
        {"name": "flip the mug", "category": "pick-and-place", "canonical": "flip the mug"},
        {"name": "flipping mugs", "category": "pick-and-place", "canonical": "flipping mugs"},
        {"name": "fold", "category": "folding", "canonical": "fold"},
        {"name": "plates into rack", "category": "insertion-ejection", "canonical": "plates into rack"}]
    assert c.proposed_merges() == [{"key": "flip mug", "into": "flip the mug", "variants": ["flipping mugs"]}]
