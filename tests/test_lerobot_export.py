"""`abc export lerobot`: catalog episodes out as a LeRobot v3.0 dataset, read back by the LeRobot reader and
ingested again with their values (the real `lerobot` package is not installable beside torch 2.13)."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from abc_cli.main import app
from abc_core import layout
from abc_core.data.lerobot_export import ExportEpisode, export_lerobot
from abc_core.formats import lerobot, synthetic
from abc_core.video.cache import CacheEpisode
from catalog import Catalog

runner = CliRunner()
pytestmark = pytest.mark.usefixtures("prefect_harness")


@pytest.fixture
def prepared(workspace, tmp_path):
    from flows.prepare_data import prepare_data

    synthetic.write_dataset(tmp_path / "raw", episodes=3, seconds=1.0, size=(64, 48))
    prepare_data([str(tmp_path / "raw")], "recorder", "demo", val_fraction=0.0, image_size=64)
    catalog = Catalog(workspace.catalog_path)
    first = catalog.rows("SELECT min(episode_id) AS e FROM episodes")[0]["e"]
    catalog.cut_steps({("demo", first): [(0, 4)]}, "head")  # an idle head: the export starts after it
    return catalog


def test_export_reads_back_and_ingests_with_its_values(prepared, workspace, tmp_path):
    from flows.prepare_data import prepare_data

    out = tmp_path / "export"
    result = runner.invoke(app, ["export", "lerobot", str(out), "--dataset", "demo", "--episodes-per-file", "2"])
    assert result.exit_code == 0, result.output
    rows = prepared.select_episodes(datasets=["demo"])
    info = json.loads((out / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 3 and info["fps"] == 30
    assert info["total_frames"] == sum((r.get("stop") or r["num_steps"]) - r.get("start", 0) for r in rows)
    assert (out / "data/chunk-000/file-001.parquet").is_file()  # 2 episodes per file: a second file
    meta = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [(m["abc/episode_id"], m["abc/start_step"]) for m in meta] == [
        (r["episode_id"], r.get("start", 0)) for r in rows]

    uris = lerobot.discover(out)
    assert len(uris) == 3
    for uri, row in zip(uris, rows, strict=True):
        ep = lerobot.read(uri)
        values = CacheEpisode(row["cache_uri"]).states_actions()[row.get("start", 0):row.get("stop")]
        assert np.allclose(ep.states, values[:, :layout.DIM], atol=1e-6)  # float32, as LeRobot keeps them
        assert np.allclose(ep.actions, values[:, layout.DIM:], atol=1e-6)
        assert ep.prompt == row["prompt"] and ep.num_steps == len(values)
        frames = list(ep.frames())
        stacked = list(CacheEpisode(row["cache_uri"]).frames())[row.get("start", 0):row.get("stop")]
        top = np.array([f["top"] for f in frames], np.int16)
        assert top.shape == (len(values), 64, 64, 3)
        assert np.abs(top - np.array([s[:64] for s in stacked], np.int16)).mean() < 4  # re-encoded once more

    prepare_data([str(out)], "lerobot", "again", val_fraction=0.0, image_size=64)
    again = prepared.select_episodes(datasets=["again"])
    assert [r["num_steps"] for r in again] == [(r.get("stop") or r["num_steps"]) - r.get("start", 0) for r in rows]
    assert [r["prompt"] for r in again] == [r["prompt"] for r in rows]


def test_export_refusals_and_a_lower_rate(prepared, tmp_path):
    rows = prepared.select_episodes(datasets=["demo"])
    episodes = [ExportEpisode(r["cache_uri"], r["dataset"], r["episode_id"], r["prompt"], r["operator_id"],
                              r.get("start", 0), r.get("stop")) for r in rows]
    half = export_lerobot(episodes[1:2], tmp_path / "half", fps=15)
    assert half["frames"] == (rows[1]["num_steps"] + 1) // 2
    assert json.loads((tmp_path / "half/meta/info.json").read_text())["fps"] == 15
    assert pq.read_table(tmp_path / "half/data/chunk-000/file-000.parquet").num_rows == half["frames"]
    with pytest.raises(FileExistsError, match="exists"):
        export_lerobot(episodes, tmp_path / "half")
    with pytest.raises(ValueError, match="fps 7: the data is at 30 Hz"):
        export_lerobot(episodes, tmp_path / "seven", fps=7)
    refused = runner.invoke(app, ["export", "lerobot", str(tmp_path / "none"), "--where", "task = 'nothing'"])
    assert refused.exit_code == 2 and "no indexed episode matches" in refused.output
    assert not (tmp_path / "seven").exists() and not list(tmp_path.glob(".tmp-*"))
