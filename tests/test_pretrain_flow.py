"""The pretrain flow through a real Prefect harness on a prepared catalog: SQL selection, checkpoints in the
catalog, artifacts, and a rerun that resumes instead of training again."""

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from abc_cli.main import app
from abc_core.formats import synthetic
from abc_core.train.checkpoint import read_policy_config
from catalog import Catalog

pytestmark = pytest.mark.usefixtures("prefect_harness")


def test_pretrain_selects_by_sql_trains_and_resumes(workspace, tmp_path):
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterKey

    from flows.prepare_data import prepare_data
    from flows.pretrain import pretrain

    synthetic.write_dataset(tmp_path / "demo", episodes=4, seconds=1.0, size=(64, 48))
    prepare_data([str(tmp_path / "demo")], "recorder", "demo", val_fraction=0.25, image_size=96)
    tiny = {"steps": 2, "batch_size": 2, "warmup_steps": 1, "eval_every": 2, "checkpoint_every": 2}
    summary = pretrain(datasets=["demo"], where="operator_id = 'op-0'", train=tiny)
    catalog = Catalog(workspace.catalog_path)
    run = catalog.rows("SELECT * FROM runs")[0]
    assert run["status"] == "finished" and run["kind"] == "pretrain" and run["run_id"] == summary["run_id"]
    assert '"where": "operator_id = \'op-0\'"' in run["selection"]
    assert catalog.rows("SELECT count(*) AS n FROM checkpoints")[0]["n"] == 1
    assert (workspace.runs_dir / run["run_id"] / "loss_curves.png").is_file()

    again = pretrain(datasets=["demo"], where="operator_id = 'op-0'", train=tiny)
    assert again["run_id"] == summary["run_id"] and again["step"] == 2
    assert catalog.rows("SELECT count(*) AS n FROM checkpoints")[0]["n"] == 1  # resumed at the end: nothing new
    # the tiny preset's estimate head reads the camera summaries (adaln) where the data records no environment state
    assert catalog.checkpoint(summary["last"])["conditioning"] == "adaln"
    xattn = pretrain(datasets=["demo"], train=tiny, policy={"conditioning": "xattn"})  # a field the flow also takes
    assert catalog.checkpoint(xattn["last"])["conditioning"] == "xattn" and xattn["run_id"] != summary["run_id"]
    for run_id, space, widths in ((summary["run_id"], "tool", (34, 20)),  # the tiny preset's tool-point actions
                                  (pretrain(datasets=["demo"], train=tiny, policy={"action_space": "joint"})["run_id"],
                                   "joint", (14, 14))):
        stats = json.loads((workspace.runs_dir / run_id / "norm_stats.json").read_text())["norm_stats"]
        assert (len(stats["state"]["mean"]), len(stats["actions"]["mean"])) == widths  # the run's own, in its space
        last = catalog.rows("SELECT path FROM checkpoints WHERE run_id = ? ORDER BY step DESC", [run_id])[0]
        assert read_policy_config(Path(last["path"])).action_space == space
    selected = catalog.run_episodes(summary["run_id"])
    catalog.drop_episodes(catalog.episode_keys("operator_id = 'op-0'"), "edited after the run", "op-0")
    same = pretrain(data_of=summary["run_id"], train=tiny, run_name="same-data")  # what it drew, before the edit
    assert catalog.run_episodes(same["run_id"]) == selected and selected["train"]
    with pytest.raises(ValueError, match="data_of replaces the selection"):
        pretrain(data_of=summary["run_id"], where="true", train=tiny)
    catalog.restore_episodes(catalog.episode_keys("operator_id = 'op-0'"), "op-0")

    import asyncio

    async def artifact_keys(wanted: set[str]) -> set[str]:
        async with get_client() as client:
            found = await client.read_artifacts(artifact_filter=ArtifactFilter(key=ArtifactFilterKey(
                any_=sorted(wanted))))
            return {a.key for a in found}

    wanted = {f"checkpoints-{summary['run_id']}", f"loss-curves-{summary['run_id']}"}
    assert asyncio.run(artifact_keys(wanted)) == wanted

    from flows.finetune import finetune

    parent = summary["last"]
    tuned = finetune(parent, datasets=["demo"], where="operator_id = 'op-1'", train=tiny)
    child = catalog.rows("SELECT * FROM checkpoints WHERE run_id = ?", [tuned["run_id"]])[0]
    assert child["parent"] == parent and child["preset"] == "tiny"
    assert catalog.rows("SELECT kind, parent FROM runs WHERE run_id = ?", [tuned["run_id"]])[0] == {
        "kind": "finetune", "parent": parent}
    lineage = catalog.rows("SELECT ancestor FROM checkpoint_lineage WHERE checkpoint_id = ?", [child["checkpoint_id"]])
    assert [r["ancestor"] for r in lineage] == [parent]
    parent_norm = (workspace.runs_dir / run["run_id"] / "norm_stats.json").read_text()
    assert (workspace.runs_dir / tuned["run_id"] / "norm_stats.json").read_text() == parent_norm  # kept


def test_train_cli_refuses_bad_parameters_before_any_work(workspace):
    runner = CliRunner()
    result = runner.invoke(app, ["train", "--preset", "XXL"])
    assert result.exit_code == 2 and "preset 'XXL'" in result.output
    result = runner.invoke(app, ["train", "--action-space", "cartesian"])
    assert result.exit_code == 2 and "action space 'cartesian'" in result.output
    result = runner.invoke(app, ["train", "--mixture", "a:1"])
    assert result.exit_code == 2 and "--mixture" in result.output
    result = runner.invoke(app, ["finetune", "some-run/step_0000001", "--steps", "0"])
    assert result.exit_code == 2 and "steps 0: expected >= 1" in result.output
    result = runner.invoke(app, ["dagger", "--precision", "fp8"])
    assert result.exit_code == 2 and "precision 'fp8'" in result.output
