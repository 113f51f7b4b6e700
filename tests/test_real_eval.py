"""The real-eval queue (CLI and a flow paused for input in Prefect) and the sim↔real correlation report."""

import json
import threading
import time

import numpy as np
import pytest
from scipy import stats
from typer.testing import CliRunner

from abc_cli.main import app
from abc_core.eval.report import correlations, eval_report
from catalog import Catalog

runner = CliRunner()


def add_checkpoint(catalog, name, metrics=None):
    catalog.record_checkpoint(name, name.split("/")[0], 1, "tiny", "xattn", f"/nowhere/{name}", None, None,
                              metrics or {})


def test_real_eval_queue_next_score_and_refusals(workspace):
    catalog = Catalog(workspace.catalog_path)
    add_checkpoint(catalog, "run/step_1")
    result = runner.invoke(app, ["real-eval", "queue", "-c", "run/step_1", "-t", "bottles:bottles=2", "--trials", "2"])
    assert result.exit_code == 0, result.output
    again = runner.invoke(app, ["real-eval", "queue", "-c", "run/step_1", "-t", "bottles:bottles=2", "--trials", "2"])
    assert "queued 0 more" in again.output  # a rerun queues nothing more
    assert runner.invoke(app, ["real-eval", "queue", "-c", "run/nope", "--trials", "1"]).exit_code == 2

    shown = runner.invoke(app, ["real-eval", "next"]).output
    trial = "real/run/step_1/bottles:bottles=2/0"
    assert trial in shown and "bottle0 in bin: 0..1" in shown and "time limit 120 s" in shown

    def score(*args):
        return runner.invoke(app, ["real-eval", "score", *args])

    refused = [
        (score("real/run/step_1/bottles/9", "-i", "bottle0 in bin=1"), "unknown trial"),
        (score(trial, "-i", "bottle0 in bin=2", "-i", "bottle1 in bin=0"), "outside 0..1"),
        (score(trial, "-i", "bottle0 in bin=1"), "missing items ['bottle1 in bin']"),
        (score(trial, "-i", "bottle0 in bin=1", "-i", "bottle1 in bin=1", "-i", "cup=1"), "unknown items ['cup']"),
        (score(trial, "-i", "bottle0 in bin"), "expected ITEM=POINTS"),
        (score(trial, "-i", "bottle0 in bin=1", "-i", "bottle0 in bin=0", "-i", "bottle1 in bin=0"), "given twice"),
        *((score(trial, "-i", "bottle0 in bin=1", "-i", "bottle1 in bin=0", "--duration", d), "finite number")
          for d in ("-5", "nan", "inf")),
    ]
    for result, reason in refused:
        assert result.exit_code == 2 and reason in result.output, result.output
    assert catalog.rows("SELECT count(*) AS n FROM scores")[0]["n"] == 0  # nothing written by a refusal

    ok = score(trial, "-i", "bottle0 in bin=1", "-i", "bottle1 in bin=0", "--operator", "ana", "--duration", "61.5")
    assert ok.exit_code == 0 and "1/2" in ok.output
    again = score(trial, "-i", "bottle0 in bin=1", "-i", "bottle1 in bin=1")
    assert again.exit_code == 2 and "already scored" in again.output
    rows = catalog.rows("SELECT trial_id, status, score, progress, strict_success, operator, duration_s "
                        "FROM trials ORDER BY trial_id")
    assert rows == [{"trial_id": trial, "status": "scored", "score": 1, "progress": 0.5, "strict_success": False,
                     "operator": "ana", "duration_s": 61.5},
                    {"trial_id": "real/run/step_1/bottles:bottles=2/1", "status": "queued", "score": None,
                     "progress": None, "strict_success": None, "operator": None, "duration_s": None}]
    assert "queued" in runner.invoke(app, ["real-eval", "list"]).output


@pytest.mark.usefixtures("prefect_harness")
def test_the_flow_pauses_for_each_trials_rubric_in_prefect(workspace):
    from prefect.client.orchestration import get_client
    from prefect.flow_runs import resume_flow_run

    from flows.real_eval import real_eval_queue

    catalog = Catalog(workspace.catalog_path)
    add_checkpoint(catalog, "run/step_1")
    result = {}
    thread = threading.Thread(target=lambda: result.update(out=real_eval_queue(
        ["run/step_1"], ["bottles:bottles=1"], trials=1, interactive=True, timeout_s=120)))
    thread.start()

    import asyncio

    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterState, FlowRunFilterStateType
    from prefect.client.schemas.objects import StateType

    paused = FlowRunFilter(state=FlowRunFilterState(type=FlowRunFilterStateType(any_=[StateType.PAUSED])))

    async def paused_run():  # asked for by state: the session's earlier runs fill more than a page
        async with get_client() as client:
            runs = await client.read_flow_runs(flow_run_filter=paused)
            return next(iter(runs), None)

    deadline = time.monotonic() + 120
    run = None
    while run is None and time.monotonic() < deadline:
        time.sleep(0.5)
        run = asyncio.run(paused_run())
    assert run is not None, "the flow never paused for input"
    resume_flow_run(run.id, run_input={"item_0": 1, "operator": "bo", "duration_s": 30.0})
    thread.join(timeout=90)
    assert result["out"]["scored"][0]["strict_success"] is True
    row = catalog.rows("SELECT status, score, operator FROM trials")[0]
    assert row == {"status": "scored", "score": 1, "operator": "bo"}


def test_correlations_equal_scipys_and_the_report_plots_them(workspace, tmp_path):
    catalog = Catalog(workspace.catalog_path)
    sim = [0.1, 0.35, 0.5, 0.8, 0.9]
    real = [0.0, 0.3, 0.6, 0.7, 1.0]
    for i, (s, r) in enumerate(zip(sim, real, strict=True)):
        name = f"run/step_{i}"
        add_checkpoint(catalog, name, {"train_loss": 1.0 - 0.15 * i, "val_action_error": 2.0 - 0.3 * i})
        for mode, progress in (("sim", s), ("real", r)):
            trial = {"trial_id": f"{mode}/{name}/bottles/0", "checkpoint_id": name, "task": "bottles", "mode": mode,
                     "seed": 0, "status": "scored", "score": round(progress * 10), "max_score": 10,
                     "progress": progress, "strict_success": progress >= 0.8, "duration_s": 10.0,
                     "time_limit_s": 120.0, "config": json.dumps({})}
            catalog.record_trial(trial, {"x": round(progress * 10)}, {"x": 10})
    report = eval_report(catalog.checkpoint_table(), tmp_path / "report")
    got = report["correlations"]["sim vs real progress"]
    assert got["pearson_r"] == pytest.approx(stats.pearsonr(sim, real).statistic)
    assert got["pearson_p"] == pytest.approx(stats.pearsonr(sim, real).pvalue)
    assert got["spearman_r"] == pytest.approx(stats.spearmanr(sim, real).statistic)
    assert got["n"] == 5
    loss = report["correlations"]["train loss vs sim success"]
    assert loss["n"] == 5 and loss["pearson_r"] < 0  # lower loss, more success in this data
    assert (tmp_path / "report" / "sim_vs_real.png").stat().st_size > 10_000
    assert correlations([1, 2], [3, 4])["pearson_r"] is None  # too few points to say anything
    shown = runner.invoke(app, ["report", "eval", "--out", str(tmp_path / "cli")])
    assert shown.exit_code == 0 and "sim vs real progress" in shown.output
    assert np.isclose(report["rows"][0]["sim_progress"], 0.1)
