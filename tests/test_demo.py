"""`abc demo`: the whole DAG at a micro scale through the CLI, then a rerun that resumes instead of redoing."""

import pytest
from typer.testing import CliRunner

from abc_cli.main import app
from abc_core.sim import EVAL_SEED
from catalog import Catalog

runner = CliRunner()
MICRO = ["--episodes", "3", "--pretrain-steps", "4", "--finetune-steps", "2", "--dagger-episodes", "1",
         "--dagger-steps", "2", "--trials", "1", "--seconds", "1", "--real-trials", "2"]


def counts(catalog: Catalog) -> dict:
    return catalog.rows("""SELECT
        (SELECT count(*) FROM episodes WHERE status = 'indexed') AS episodes,
        (SELECT count(*) FROM runs WHERE status = 'finished') AS runs,
        (SELECT count(*) FROM train_metrics) AS metrics,
        (SELECT count(*) FROM trials WHERE mode = 'sim') AS sim_trials,
        (SELECT count(*) FROM trials WHERE mode = 'real') AS real_trials,
        (SELECT count(*) FROM dagger_rounds) AS rounds""")[0]


@pytest.mark.usefixtures("prefect_harness")
def test_demo_runs_the_whole_dag_and_a_rerun_resumes(workspace):
    result = runner.invoke(app, ["demo", *MICRO])
    assert result.exit_code == 0, result.output
    catalog = Catalog(workspace.catalog_path)
    runs = {r["kind"]: r["run_id"] for r in catalog.rows("SELECT kind, run_id FROM runs")}
    assert set(runs) == {"pretrain", "finetune", "dagger"}
    # the DAgger checkpoint descends from the finetuned one, which descends from the pretrained one
    dagger = catalog.rows("SELECT new_checkpoint, episodes FROM dagger_rounds")
    assert len(dagger) == 1 and dagger[0]["episodes"] == 1
    ancestors = catalog.rows("SELECT ancestor FROM checkpoint_lineage WHERE checkpoint_id = ? ORDER BY depth",
                             [dagger[0]["new_checkpoint"]])
    assert [a["ancestor"].split("/")[0] for a in ancestors] == [runs["finetune"], runs["pretrain"]]
    # every checkpoint scored in sim on the first held-out seed; the first one's real-robot trials queued, not scored
    scored = catalog.rows("SELECT checkpoint_id, seed FROM trials WHERE mode = 'sim' ORDER BY checkpoint_id")
    assert {s["checkpoint_id"].split("/")[0] for s in scored} == set(runs.values()) and {s["seed"] for s in scored} \
        == {EVAL_SEED}
    real = catalog.rows("SELECT checkpoint_id, status FROM trials WHERE mode = 'real'")
    assert [r["status"] for r in real] == ["queued", "queued"] and real[0]["checkpoint_id"].startswith("demo-pretrain/")
    demo_seeds = catalog.rows("SELECT episode_id FROM episodes WHERE dataset = 'sim-bottles1' ORDER BY episode_id")
    assert [e["episode_id"] for e in demo_seeds] == [f"bottles-bottles1-seed{s:05d}" for s in range(3)]
    assert (workspace.report_dir / "index.html").is_file() and list(workspace.evals_dir.rglob("*.mp4"))
    output = result.output.replace("\n", "")
    assert str(workspace.report_dir / "index.html") in output and "real-robot queue" in result.output

    before = counts(catalog)
    again = runner.invoke(app, ["demo", *MICRO])
    assert again.exit_code == 0, again.output
    assert counts(catalog) == before  # nothing recorded, trained, evaluated or queued twice


def test_demo_refuses_an_empty_setting_before_it_starts(workspace):
    result = runner.invoke(app, ["demo", "--episodes", "0", "--trials", "0"])
    assert result.exit_code != 0 and "episodes 0, trials 0; expected at least 1" in result.output
    assert not workspace.catalog_path.exists()
