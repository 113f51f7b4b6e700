"""The workspace at a glance: one HTML page with its PNGs, drawn from the catalog's rows (`workspace_summary`).
Hours of data by task,
category and operator; every run's loss curves; scores per checkpoint and task; the sim↔real scatter; DAgger
rounds; links to the rollout videos. Every file is written to a temporary name, then renamed, the page last."""

from __future__ import annotations

import html
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path

from abc_core.eval.report import eval_report
from abc_core.plots import pyplot, save_png

# an image that fails to load says so on the page (and the browser test looks for it)
_IMG = ('<img src="{src}" alt="{alt}" onerror="this.classList.add(\'missing\');'
        'this.insertAdjacentText(\'afterend\', \'missing image: {src}\')">')
_STYLE = """
body { font: 14px/1.45 system-ui, sans-serif; margin: 2em auto; max-width: 1200px; color: #222; }
h1 { font-size: 1.6em; } h2 { margin-top: 2em; border-bottom: 1px solid #ddd; }
table { border-collapse: collapse; margin: .6em 0 1.2em; font-variant-numeric: tabular-nums; }
th, td { padding: .25em .7em; border-bottom: 1px solid #eee; text-align: right; }
th { background: #f5f5f7; } td:first-child, th:first-child { text-align: left; }
img { max-width: 100%; border: 1px solid #eee; } .note { color: #666; } .missing { outline: 3px solid red; }
"""


def _fmt(value) -> str:
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, datetime):
        return f"{value:%Y-%m-%d %H:%M}"
    if isinstance(value, float):
        return f"{value:.4g}" if abs(value) < 1e4 else f"{value:,.0f}"
    return str(value)


def _table(rows: Sequence[dict], columns: Sequence[str] | None = None, formats: dict | None = None) -> str:
    if not rows:
        return '<p class="note">none yet</p>'
    columns = list(columns or rows[0])
    formats = formats or {}
    head = "".join(f"<th>{html.escape(c.replace('_', ' '))}</th>" for c in columns)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(formats.get(c, _fmt)(r[c]))}</td>" for c in columns)
                   + "</tr>" for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def percent(value) -> str:
    return "–" if value is None else f"{100 * value:.0f}%"


def hours(value) -> str:
    return "–" if value is None else f"{value:.3f} h ({60 * value:.1f} min)"


def _hours_png(groups: dict[str, list[dict]], path: Path) -> str | None:
    if not any(groups.values()):
        return None
    plt = pyplot()
    fig, axes = plt.subplots(1, len(groups), figsize=(4.2 * len(groups), 3.2))
    for ax, (key, rows) in zip(axes, groups.items(), strict=True):
        ax.barh([str(r[key]) for r in rows][::-1], [60 * r["hours"] for r in rows][::-1], color="#4c72b0")
        ax.set_title(f"minutes by {key.replace('_id', '')}", fontsize=10)
        ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    return save_png(fig, path).name


def _curves_png(metrics: list[dict], runs: list[dict], path: Path) -> str | None:
    if not metrics:
        return None
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.6))
    for run in runs:
        for ax, name in zip(axes, ("train_loss", "val_loss", "val_action_error"), strict=True):
            points = [(m["step"], m["value"]) for m in metrics if m["run_id"] == run["run_id"] and m["name"] == name]
            if points:
                ax.plot(*zip(*points, strict=True), label=run["run_id"], marker="." if len(points) < 30 else None)
    for ax, name in zip(axes, ("train loss", "val loss", "val action error"), strict=True):
        ax.set_title(name, fontsize=10)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    axes[-1].legend(fontsize=7)
    fig.tight_layout()
    return save_png(fig, path).name


def _scores_png(scores: list[dict], path: Path) -> str | None:
    sim = [s for s in scores if s["mode"] == "sim"]
    if not sim:
        return None
    plt = pyplot()
    tasks = sorted({s["task"] for s in sim})
    fig, axes = plt.subplots(1, len(tasks), figsize=(max(5.0, 1.0 + 0.9 * len(sim)), 3.8), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        rows = [s for s in sim if s["task"] == task]
        x = range(len(rows))
        for offset, key, label, colour in ((-0.27, "progress", "progress", "#4c72b0"),
                                           (0.0, "max_progress", "max progress", "#8172b2"),
                                           (0.27, "strict_success", "strict success", "#55a868")):
            ax.bar([i + offset for i in x], [r[key] for r in rows], 0.27, label=label, color=colour)
        ax.set_xticks(list(x), [r["checkpoint_id"] for r in rows], rotation=30, ha="right", fontsize=7)
        ax.set_ylim(0, 1.05)
        ax.set_title(f"sim: {task}", fontsize=10)
        ax.legend(fontsize=7)
    fig.tight_layout()
    return save_png(fig, path).name


def _dagger_png(rounds: list[dict], path: Path) -> str | None:
    if not rounds:
        return None
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.4))
    labels = [f"{r['task']} #{r['round']}" for r in rounds]
    axes[0].bar(labels, [r["intervention_ratio"] for r in rounds], color="#c44e52")
    axes[0].set_title("intervention ratio", fontsize=10)
    x = range(len(rounds))
    axes[1].bar([i - 0.2 for i in x], [r["sim_before"] or 0 for r in rounds], 0.4, label="before")
    axes[1].bar([i + 0.2 for i in x], [r["sim_after"] or 0 for r in rounds], 0.4, label="after")
    axes[1].set_xticks(list(x), labels)
    axes[1].set_title("sim progress before → after", fontsize=10)
    axes[1].legend(fontsize=7)
    for ax in axes:
        ax.set_ylim(0, 1.05)
    fig.tight_layout()
    return save_png(fig, path).name


def write_report(data: dict, out_dir: Path, workspace: str = "") -> Path:
    """`out_dir/index.html` and its PNGs from the catalog's `workspace_summary()`; returns the page's path."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    pngs = {
        "hours": _hours_png({"task": data["by_task"], "category": data["by_category"],
                             "operator_id": data["by_operator"]}, out_dir / "hours.png"),
        "curves": _curves_png(data["metrics"], data["runs"], out_dir / "loss_curves.png"),
        "scores": _scores_png(data["scores"], out_dir / "scores.png"),
        "dagger": _dagger_png(data["rounds"], out_dir / "dagger.png"),
    }
    evaluation = eval_report(data["checkpoints"], out_dir)
    real = any(r["real_progress"] is not None for r in evaluation["rows"])

    def image(key: str, alt: str) -> str:
        return _IMG.format(src=html.escape(pngs[key]), alt=alt) if pngs.get(key) else ""

    t = data["totals"]
    rates = {"strict_success": percent, "progress": percent, "max_progress": percent, "intervention_ratio": percent,
             "sim_before": percent, "sim_after": percent, "hours": hours}
    correlations = [{"pair": k, **{c: v[c] for c in ("n", "pearson_r", "pearson_p", "spearman_r", "spearman_p")}}
                    for k, v in evaluation["correlations"].items()]
    videos = "".join(
        f'<li><a href="{html.escape(Path(v["video"]).as_uri())}">{html.escape(v["trial_id"])}</a> '
        f'({v["score"]}/{v["max_score"]})</li>' for v in data["videos"] if v["video"] and Path(v["video"]).is_file())
    sections = [
        f"<h1>ABC workspace report</h1><p class=\"note\">{html.escape(workspace)} · generated "
        f"{datetime.now(UTC):%Y-%m-%d %H:%M} UTC</p>",
        f"<p id=\"totals\">{t['episodes']} usable episodes · {hours(t['hours'])} · {t['tasks']} tasks · "
        f"{t['operators']} operators · {t['failed']} failed</p>",
        "<h2>Data</h2>" + image("hours", "hours of data") + "<h3>by task</h3>"
        + _table(data["by_task"], formats=rates) + "<h3>by category</h3>" + _table(data["by_category"], formats=rates)
        + "<h3>by operator</h3>" + _table(data["by_operator"], formats=rates),
        "<h2>Training</h2>" + _table(data["runs"]) + image("curves", "loss curves"),
        "<h2>Scores per checkpoint and task</h2>" + _table(data["scores"], formats=rates) + image("scores", "scores")
        + "<h3>real-eval queue</h3>" + _table(data["queue"]),
        "<h2>Sim ↔ real</h2>" + ("" if real else '<p class="note">no real trials scored yet: the sim-vs-real '
                                  "panels fill in once operators score the queue (abc real-eval score)</p>")
        + _table(correlations) + _IMG.format(src=Path(evaluation["plot"]).name, alt="sim vs real"),
        "<h2>DAgger rounds</h2>" + _table(data["rounds"], formats=rates) + image("dagger", "DAgger rounds"),
        "<h2>Rollout videos</h2>" + (f"<ul>{videos}</ul>" if videos else '<p class="note">none yet</p>'),
    ]
    page = ("<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>ABC workspace report</title>"
            f"<style>{_STYLE}</style></head><body>{''.join(sections)}</body></html>")
    path = out_dir / "index.html"
    tmp = out_dir / ".index.html.tmp"
    tmp.write_text(page, encoding="utf-8")
    tmp.replace(path)
    return path
