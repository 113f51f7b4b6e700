"""`abc report`: the workspace page, looked at in Debian's headless chromium."""

import re
import shutil
import subprocess
from datetime import datetime

import cv2
import numpy as np
from typer.testing import CliRunner

from abc_cli.main import app
from abc_core.report import hours, percent
from catalog import Catalog
from catalog.db import EpisodeRow

runner = CliRunner()
CHROMIUM = shutil.which("chromium")


def browse(page, *flags: str) -> str:
    assert CHROMIUM, "Debian's chromium is missing: `make system` installs it"
    done = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                           "--virtual-time-budget=10000", *flags, page.as_uri()],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return done.stdout


def fill(catalog: Catalog) -> None:
    """A small workspace's worth of rows, written through the catalog's own API."""
    for i, (task, operator, seconds) in enumerate([("bottles", "op-careful", 30.0), ("bottles", "op-fast", 18.0),
                                                   ("mugs", "op-fast", 42.0)]):
        catalog.record_ingested(EpisodeRow("sim", f"e{i}", task, operator, "p", datetime(2026, 1, 1), seconds,
                                           int(seconds * 30), f"/data/e{i}", "recorder"),
                                category="pick-and-place")
    for run, parent in (("base", None), ("tuned", "base/step_0000020")):
        catalog.record_run(run, "pretrain" if parent is None else "finetune", {}, f"/runs/{run}", parent)
        for step in (10, 20):
            catalog.record_metrics(run, step, {"train_loss": 1.0 / step, "val_loss": 1.2 / step,
                                               "val_action_error": 2.0 / step})
        catalog.record_checkpoint(f"{run}/step_0000020", run, 20, "tiny", "xattn", f"/runs/{run}/20", parent, None,
                                  {"train_loss": 0.05, "val_action_error": 0.1})
    for checkpoint, wins in (("base/step_0000020", 1), ("tuned/step_0000020", 3)):
        for seed in range(4):
            won = int(seed < wins)
            catalog.record_trial({"trial_id": f"sim/{checkpoint}/bottles/{seed}", "checkpoint_id": checkpoint,
                                  "task": "bottles", "mode": "sim", "seed": seed, "status": "scored", "score": won,
                                  "max_score": 1, "progress": float(won), "strict_success": bool(won),
                                  "max_progress": float(won or seed == 3),  # seed 3's bottle bounced back out
                                  "duration_s": 9.0, "time_limit_s": 120.0},
                                 {"bottle0 in bin": won}, {"bottle0 in bin": 1})
        for n, trial in enumerate(catalog.queue_real_trials(checkpoint, "bottles", 3, {"bottle0 in bin": 1}, 120)):
            if n < 2:
                catalog.score_real_trial(trial, {"bottle0 in bin": int(n < wins)})
    catalog.record_round({"round_id": "bottles-r1", "round": 1, "task": "bottles", "parent_checkpoint":
                          "base/step_0000020", "new_checkpoint": "tuned/step_0000020", "dataset": "dagger-r1",
                          "episodes": 2, "steps": 400, "intervention_steps": 140, "intervention_ratio": 0.35,
                          "sim_before": 0.25, "sim_after": 0.75})


def test_report_renders_the_catalog_in_a_headless_browser(workspace, tmp_path):
    catalog = Catalog(workspace.catalog_path)
    fill(catalog)
    result = runner.invoke(app, ["report"])
    assert result.exit_code == 0, result.output
    page = workspace.report_dir / "index.html"
    assert page.is_file() and str(page) in result.output.replace("\n", "")

    dom = browse(page, "--dump-dom")
    # the numbers the browser shows are the catalog's
    bottles = catalog.rows("SELECT hours FROM hours_by_task WHERE task = 'bottles'")[0]["hours"]
    assert f"<td>{hours(bottles)}</td>" in dom and "3 usable episodes" in dom
    fast = catalog.rows("SELECT episodes FROM hours_by_operator WHERE operator_id = 'op-fast'")[0]["episodes"]
    assert f"<td>op-fast</td><td>{fast}</td>" in dom
    for s in catalog.rows("SELECT * FROM checkpoint_scores"):
        row = f"<td>{s['checkpoint_id']}</td><td>{s['task']}</td><td>{s['mode']}</td><td>{s['trials']}</td>" \
              f"<td>{percent(s['strict_success'])}</td><td>{percent(s['progress'])}</td>" \
              f"<td>{percent(s['max_progress'])}</td>"
        assert row in dom, row
    assert f"<td>base/step_0000020</td><td>bottles</td><td>sim</td><td>4</td><td>{percent(0.25)}</td>" \
           f"<td>{percent(0.25)}</td><td>{percent(0.5)}</td>" in dom  # max progress counts the bounced bottle
    assert "<td>tuned/step_0000020</td><td>bottles</td><td>1</td>" in dom  # one real trial still queued
    assert f"<td>{percent(0.35)}</td><td>{percent(0.25)}</td><td>{percent(0.75)}</td>" in dom  # the DAgger round
    assert "no real trials scored yet" not in dom  # both checkpoints have real scores: sim↔real is filled in
    assert dom.count("<img ") == 5 and 'class="missing"' not in dom  # every PNG loaded

    shot = tmp_path / "report.png"
    browse(page, f"--screenshot={shot}", "--window-size=1200,2400")
    pixels = cv2.imread(str(shot))
    assert pixels.shape[:2] == (2400, 1200)
    # the plots' coloured bars and lines are on the rendered page, not just text on white
    blue = np.all(np.abs(pixels.astype(int) - [176, 114, 76]) < 30, axis=-1)  # #4c72b0 in BGR
    assert blue.sum() > 2000

    (workspace.report_dir / "loss_curves.png").unlink()
    broken = browse(page, "--dump-dom")
    assert re.findall(r'<img [^>]*class="missing"[^>]*>', broken) == re.findall(r'<img [^>]*loss_curves[^>]*>', broken)


def test_report_of_an_empty_workspace(workspace):
    result = runner.invoke(app, ["report"])
    assert result.exit_code == 0, result.output
    text = (workspace.report_dir / "index.html").read_text()
    assert "0 usable episodes" in text and "none yet" in text and "no real trials scored yet" in text
