"""The DuckDB catalog: migrations, views, one writer at a time, read-only queries."""

import subprocess
import sys
import textwrap
import time
from datetime import datetime

import pytest

from catalog import Catalog, CatalogLocked, ReadOnlyViolation
from catalog.db import MIGRATIONS, EpisodeRow


def row(i, task="pick", operator="op-0", seconds=60.0, subtasks=()):
    return EpisodeRow("ds", f"e{i}", task, operator, "prompt", datetime(2026, 1, 1 + i), seconds, int(seconds * 30),
                      f"file:///data/e{i}", "recorder", subtasks)


def test_migrations_apply_once(tmp_path):
    c = Catalog(tmp_path / "catalog.duckdb")
    versions = sorted(int(f.name.split("_")[0]) for f in MIGRATIONS.glob("*.sql"))
    assert c.migrate() == versions == list(range(1, len(versions) + 1))
    assert c.migrate() == []
    assert c.schema_version() == versions[-1]
    names = {r["table_name"] for r in c.rows("SELECT table_name FROM information_schema.tables")}
    assert {"datasets", "tasks", "task_categories", "operators", "episodes", "subtasks", "hours_by_task",
            "hours_by_category", "hours_by_operator", "annotated_hours", "runs", "checkpoints", "train_metrics",
            "checkpoint_lineage", "trials", "scores", "checkpoint_scores"} <= names
    assert len(c.rows("SELECT * FROM task_categories")) == 7


def test_views_sum_hours(tmp_path):
    c = Catalog(tmp_path / "catalog.duckdb")
    c.ensure_dataset("ds", "recorder", "file:///data")
    c.record_ingested(row(0, "pick", "op-0", 3600, [(0, 54000, "reach")]), category="pick-and-place")
    c.record_ingested(row(1, "pick", "op-1", 1800))
    c.record_ingested(row(2, "fold", "op-1", 7200), category="folding")
    c.record_failed("ds", "e3", "file:///data/e3", "recorder", "ingest", "e3: broken")
    assert c.rows("SELECT task, category, episodes, hours FROM hours_by_task") == [
        {"task": "fold", "category": "folding", "episodes": 1, "hours": 2.0},
        {"task": "pick", "category": "pick-and-place", "episodes": 2, "hours": 1.5}]
    assert [(r["operator_id"], r["hours"]) for r in c.rows("SELECT * FROM hours_by_operator")] == [
        ("op-1", 2.5), ("op-0", 1.0)]
    assert [(r["category"], r["hours"]) for r in c.rows("SELECT * FROM hours_by_category")] == [
        ("folding", 2.0), ("pick-and-place", 1.5)]
    pick = c.rows("SELECT * FROM annotated_hours WHERE task = 'pick'")[0]
    assert (pick["annotated_episodes"], pick["annotated_hours"], pick["subtask_hours"]) == (1, 1.0, 0.5)


def test_reingest_replaces_a_failed_row_with_another_id(tmp_path):
    c = Catalog(tmp_path / "catalog.duckdb")
    c.ensure_dataset("ds", "abc-mcap", "file:///data")
    c.record_failed("ds", "folder-id", "file:///data/e0", "abc-mcap", "ingest", "truncated")
    c.record_ingested(row(0, subtasks=[(0, 10, "a")]))
    c.record_ingested(row(0, subtasks=[(0, 10, "a")]))
    assert [(r["episode_id"], r["status"]) for r in c.episodes("ds")] == [("e0", "ingested")]
    assert c.query("SELECT count(*) FROM subtasks")[1] == [(1,)]


def test_query_is_read_only_for_the_catalog_and_for_the_machine(tmp_path):
    c = Catalog(tmp_path / "catalog.duckdb")
    c.migrate()
    secret = tmp_path / "secret.txt"
    secret.write_text("key=1234")
    out = tmp_path / "out"
    refused = {
        "DELETE FROM episodes": "a DELETE statement",
        f"COPY episodes TO '{out}.csv'": "a COPY statement",
        f"EXPORT DATABASE '{out}'": "a EXPORT statement",
        "SELECT 1; SELECT 2": "one per call: 2 statements",
        f"SELECT 1; COPY episodes TO '{out}.csv'": "2 statements",
        f"SELECT * FROM read_text('{secret}')": "without file or network access",
        f"SELECT * FROM glob('{tmp_path}/*')": "without file or network access",
        f"SELECT * FROM read_csv('{secret}')": "without file or network access",
        "INSTALL httpfs": "a LOAD statement",
        "LOAD httpfs": "a LOAD statement",
        f"ATTACH '{out}.duckdb'": "a ATTACH statement",
        "PRAGMA enable_profiling": "a PRAGMA statement",
        "SET enable_external_access = true": "a SET statement",
    }
    for sql, reason in refused.items():
        with pytest.raises(ReadOnlyViolation, match="read-only") as e:
            c.query(sql)
        assert reason in str(e.value), (sql, str(e.value))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["catalog.duckdb", "secret.txt"]  # nothing written
    assert c.query("SELECT count(*) AS n FROM episodes") == (["n"], [(0,)])
    assert c.query("EXPLAIN SELECT * FROM episodes")[1]


HOLD_LOCK = textwrap.dedent("""
    import sys, time, duckdb
    con = duckdb.connect(sys.argv[1])
    print("locked", flush=True)
    time.sleep(float(sys.argv[2]))
    con.close()
""")


def hold_lock(path, seconds):
    p = subprocess.Popen([sys.executable, "-c", HOLD_LOCK, str(path), str(seconds)], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "locked"
    return p


def test_writer_waits_for_another_process_to_release_the_lock(tmp_path):
    c = Catalog(tmp_path / "catalog.duckdb")
    c.migrate()
    holder = hold_lock(c.path, 1.5)
    start = time.monotonic()
    c.ensure_dataset("ds", "recorder", "file:///data")
    waited = time.monotonic() - start
    holder.wait()
    assert waited > 0.5  # it really had to wait for the other process
    assert c.datasets() == ["ds"]


def test_writer_gives_up_with_a_clear_error(tmp_path):
    c = Catalog(tmp_path / "catalog.duckdb", lock_timeout_s=0.5)
    c.migrate()
    holder = hold_lock(c.path, 3)
    try:
        with pytest.raises(CatalogLocked, match="still locked by another process"):
            c.ensure_dataset("ds", "recorder", "file:///data")
    finally:
        holder.kill()
        holder.wait()
