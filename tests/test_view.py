"""`abc view`: an episode as a Rerun recording, read back from the .rrd file: the entities a curator looks at,
a row per step where there should be one."""

from collections import Counter

import pytest
from typer.testing import CliRunner

from abc_cli.main import app
from abc_core import layout
from abc_core.formats import synthetic
from catalog import Catalog

runner = CliRunner()


@pytest.mark.usefixtures("prefect_harness")
def test_view_records_cameras_joints_subtasks_cuts_and_quality(workspace, tmp_path):
    from rerun.chunk import RrdReader

    from flows.prepare_data import prepare_data

    synthetic.write_dataset(tmp_path / "raw", episodes=2, seconds=1.0, size=(64, 48))
    prepare_data([str(tmp_path / "raw")], "recorder", "demo", val_fraction=0.0, image_size=64)
    catalog = Catalog(workspace.catalog_path)
    row = catalog.rows("SELECT episode_id, num_steps FROM episodes ORDER BY episode_id LIMIT 1")[0]
    catalog.cut_steps({("demo", row["episode_id"]): [(0, 5)]}, "head")
    out = tmp_path / "one.rrd"
    result = runner.invoke(app, ["view", f"demo/{row['episode_id']}", "--out", str(out)])
    assert result.exit_code == 0, result.output

    rows = Counter()
    for chunk in RrdReader(out).stream().to_chunks():
        rows[chunk.entity_path] += chunk.num_rows
    root = f"/demo/{row['episode_id']}"
    n = row["num_steps"]
    assert all(rows[f"{root}/cameras/{r}"] == n for r in layout.CAMERA_ROLES), rows
    assert all(rows[f"{root}/{kind}/{j}"] == n for kind in ("state", "action") for j in layout.JOINT_NAMES)
    assert rows[f"{root}/kept"] == n and rows[f"{root}/quality"] == 1
    subtasks = catalog.rows("SELECT count(*) AS k FROM subtasks WHERE episode_id = ?", [row["episode_id"]])[0]["k"]
    assert rows[f"{root}/subtask"] == subtasks > 0
    assert f"{root}/intervention" not in rows  # recorded only for DAgger rollouts

    unknown = runner.invoke(app, ["view", "demo/nope"])
    assert unknown.exit_code == 2 and "no episode demo/nope in the catalog" in unknown.output
    both = runner.invoke(app, ["view", "--where", "dataset = 'demo'"])
    assert both.exit_code == 0 and (workspace.root / "views" / "demo-2-episodes.rrd").is_file()
