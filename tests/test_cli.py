"""The `abc` command line: clear refusals before any work, read-only SQL with exports."""

import json

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from abc_cli.main import app
from abc_core.formats import synthetic

runner = CliRunner()


def test_unknown_format_is_refused(workspace, tmp_path):
    result = runner.invoke(app, ["ingest", str(tmp_path), "--format", "rosbag"])
    assert result.exit_code == 2
    assert "rosbag" in result.output and "abc-mcap" in result.output


def test_missing_path_is_refused(workspace, tmp_path):
    result = runner.invoke(app, ["prepare-data", str(tmp_path / "nowhere")])
    assert result.exit_code == 2
    assert "nowhere: no such file or directory" in result.output


def test_unrecognised_folder_is_refused(workspace, tmp_path):
    (tmp_path / "notes.txt").write_text("hello")
    result = runner.invoke(app, ["ingest", str(tmp_path)])
    assert result.exit_code == 2 and "not a recognised episode source" in result.output


@pytest.mark.usefixtures("prefect_harness")
def test_prepare_data_then_sql(workspace, tmp_path):
    synthetic.write_dataset(tmp_path / "raw", episodes=3, seconds=1.5)
    result = runner.invoke(app, ["prepare-data", str(tmp_path / "raw"), "--format", "recorder", "--dataset", "demo"])
    assert result.exit_code == 0, result.output
    status = runner.invoke(app, ["status"]).output
    assert "indexed" in status and "pick_cube" in status and "op-0" in status
    assert len(list((workspace.dataset_cache("demo")).glob("*/episode_*/combined_camera-images-rgb.mp4"))) == 3

    query = "SELECT task, count(*) AS n, sum(num_steps) AS steps FROM episodes GROUP BY task ORDER BY task"
    out = {k: tmp_path / f"q.{k}" for k in ("csv", "json", "parquet")}
    result = runner.invoke(app, ["sql", query, "--csv", str(out["csv"]), "--json", str(out["json"]),
                                 "--parquet", str(out["parquet"])])
    assert result.exit_code == 0, result.output
    rows = json.loads(out["json"].read_text())
    assert [r["task"] for r in rows] == ["pick_cube", "stack_blocks"] and sum(r["n"] for r in rows) == 3
    assert out["csv"].read_text().splitlines()[0].replace('"', "") == "task,n,steps"
    assert pq.read_table(out["parquet"]).to_pylist() == rows

    piped = runner.invoke(app, ["sql", query, "--json", "-"])  # `-`: the export alone, on stdout
    assert piped.exit_code == 0 and json.loads(piped.stdout) == rows

    refused = runner.invoke(app, ["sql", "DROP TABLE episodes"])
    assert refused.exit_code == 2 and "read-only" in refused.output
    assert runner.invoke(app, ["sql", "SELECT count(*) FROM episodes"]).exit_code == 0


def test_tables_print_what_cells_hold_not_markup(workspace):
    """A failure's reason names its file in brackets; Rich would read `[/abs/top.mp4]` as a closing tag."""
    query = "SELECT 'episode_7: [/abs/top.mp4]' AS \"error [reason]\", '[bold]x[/bold] :smile:' AS note"
    result = runner.invoke(app, ["sql", query])
    assert result.exit_code == 0, result.output
    for text in ("episode_7: [/abs/top.mp4]", "error [reason]", "[bold]x[/bold] :smile:"):
        assert text in result.output


@pytest.mark.usefixtures("prefect_harness")
def test_an_unknown_category_is_refused_before_ingest(workspace, tmp_path):
    synthetic.write_dataset(tmp_path / "raw", episodes=1, seconds=0.5)
    result = runner.invoke(app, ["ingest", str(tmp_path / "raw"), "--format", "recorder", "--category", "handover"])
    assert result.exit_code == 2 and "unknown task category 'handover': expected one of" in result.output
    assert runner.invoke(app, ["sql", "SELECT count(*) AS n FROM episodes"]).output.count("│ 0 ") == 1


def test_data_commands_curate_tasks(workspace, tmp_path, monkeypatch):
    from datetime import datetime

    from catalog import Catalog
    from catalog.db import EpisodeRow

    monkeypatch.setenv("ABC_USER", "curator")
    catalog = Catalog(workspace.create().catalog_path)
    catalog.ensure_dataset("ds", "recorder", "file:///d")
    for i, task in enumerate(["sorting legos into containers", "sort the legos into the containers", "fold it"]):
        catalog.record_ingested(EpisodeRow("ds", f"e{i}", task, "op", task, datetime(2026, 1, 1), 60.0, 1800,
                                           f"file:///d/e{i}", "recorder"))
    out = runner.invoke(app, ["data", "tasks"]).output
    assert "sorting legos" in out and "sort the legos" not in out
    assert runner.invoke(app, ["data", "categorize", "sort the legos into the containers", "sorting"]).exit_code == 0
    bad = runner.invoke(app, ["data", "categorize", "fold it", "origami"])
    assert bad.exit_code == 2 and "unknown task category 'origami'" in bad.output
    assert runner.invoke(app, ["data", "separate-task", "sort the legos into the containers"]).exit_code == 0
    merged = runner.invoke(app, ["data", "merge-tasks", "fold it", "--into", "sort the legos into the containers"])
    assert merged.exit_code == 0 and "-> sort the legos into the containers" in merged.output
    path = tmp_path / "tasks.csv"
    assert runner.invoke(app, ["data", "task-map", "--write", str(path)]).exit_code == 0
    path.write_text(path.read_text().replace("fold it,sort the legos into the containers,sorting",
                                             "fold it,,folding"))
    read = runner.invoke(app, ["data", "task-map", "--read", str(path)])
    assert read.exit_code == 0 and "1 separated" in read.output and "1 categorized" in read.output
    assert {r["task"]: r["category"] for r in catalog.view("hours_by_task")} == {
        "fold it": "folding", "sort the legos into the containers": "sorting",
        "sorting legos into containers": "sorting"}
    assert runner.invoke(app, ["data", "edits"]).output.count("curator") == 5
    assert [r["kind"] for r in catalog.rows("SELECT kind FROM edits ORDER BY edit_id")] == [
        "categorize", "separate-task", "merge-tasks", "separate-task", "categorize"]
