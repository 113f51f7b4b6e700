"""Does simulation predict the real robot? Per checkpoint, sim against real strict success and progress with
Pearson and Spearman r and their p-values (as in the ABC paper's figure: r = 0.85 strict success, 0.91 progress),
and the offline metrics (train loss, val action error) against success, as numbers and a PNG of scatter plots."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy import stats

from abc_core.plots import pyplot, save_png


def correlations(x, y) -> dict:
    """Pearson and Spearman r with their two-sided p-values (None where fewer than 3 points or no variance)."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    out = {"n": int(len(x)), "pearson_r": None, "pearson_p": None, "spearman_r": None, "spearman_p": None}
    if len(x) >= 3 and np.ptp(x) > 0 and np.ptp(y) > 0:
        pearson, spearman = stats.pearsonr(x, y), stats.spearmanr(x, y)
        out.update(pearson_r=float(pearson.statistic), pearson_p=float(pearson.pvalue),
                   spearman_r=float(spearman.statistic), spearman_p=float(spearman.pvalue))
    return out


def with_offline_metrics(rows: list[dict]) -> list[dict]:
    """The catalog's checkpoint table (`Catalog.checkpoint_table`) with each checkpoint's metrics JSON read into
    `train_loss` and `val_action_error`."""
    out = []
    for r in rows:
        r = dict(r)
        metrics = json.loads(r.pop("metrics") or "{}")
        r["train_loss"], r["val_action_error"] = metrics.get("train_loss"), metrics.get("val_action_error")
        out.append(r)
    return out


def eval_report(checkpoints: list[dict], out_dir: Path) -> dict:
    """From the catalog's checkpoint table (sim and real success and progress per checkpoint and task, with the
    checkpoint's metrics): the table, the correlations and `sim_vs_real.png` (four scatter plots) in `out_dir`."""
    rows = with_offline_metrics(checkpoints)
    both = [r for r in rows if r["sim_progress"] is not None and r["real_progress"] is not None]
    pairs = {
        "sim vs real strict success": ([r["sim_success"] for r in both], [r["real_success"] for r in both]),
        "sim vs real progress": ([r["sim_progress"] for r in both], [r["real_progress"] for r in both]),
    }
    for metric in ("train_loss", "val_action_error"):
        scored = [r for r in rows if r[metric] is not None and r["sim_success"] is not None]
        pairs[f"{metric.replace('_', ' ')} vs sim success"] = ([r[metric] for r in scored],
                                                              [r["sim_success"] for r in scored])
    stats_ = {name: correlations(x, y) for name, (x, y) in pairs.items()}
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    plot = out_dir / "sim_vs_real.png"
    _scatter(pairs, stats_, plot)
    return {"rows": rows, "correlations": stats_, "plot": str(plot)}


def _scatter(pairs: dict, stats_: dict, path: Path) -> None:
    fig, axes = pyplot().subplots(1, len(pairs), figsize=(4.2 * len(pairs), 3.8))
    for ax, (name, (x, y)) in zip(np.atleast_1d(axes), pairs.items(), strict=True):
        ax.scatter(x, y, s=28)
        s = stats_[name]
        r = "n/a" if s["pearson_r"] is None else f"r = {s['pearson_r']:.2f} (p {s['pearson_p']:.2g})"
        ax.set_title(f"{name}\n{r}, n = {s['n']}", fontsize=9)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    save_png(fig, path, dpi=110)
