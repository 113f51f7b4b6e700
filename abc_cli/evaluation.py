"""`abc sim-eval`, `abc real-eval queue | next | score | list`, `abc report` and `abc report eval`."""

from __future__ import annotations

from pathlib import Path

import typer

from abc_cli.output import console, fail, print_rows
from abc_core.sim import EVAL_SEED, STATION_BLOCK, STATION_SEED
from abc_core.workspace import Workspace

real_eval = typer.Typer(help="Real-robot trials: queue them, take the next, enter its rubric, list them.",
                        no_args_is_help=True, add_completion=False)
report = typer.Typer(help="Reports over the catalog.", invoke_without_command=True, add_completion=False)


def _catalog():
    from catalog import Catalog

    return Catalog(Workspace.from_env().create().catalog_path)


def sim_eval(checkpoint: list[str] = typer.Option([], "--checkpoint", "-c", help="catalog ids (default: all kept)"),
             task: list[str] = typer.Option(["bottles"], "--task", "-t", help='e.g. "bottles:bottles=1", "mugs"'),
             trials: int = typer.Option(10, "--trials", "-n"),
             seed: int = typer.Option(EVAL_SEED, "--seed", help="first seed (the default "
                                       "range is kept clear of demonstrations and DAgger rollouts)"),
             max_seconds: float | None = typer.Option(None, "--max-seconds", help="cap on a trial's sim time"),
             videos: int = typer.Option(2, "--videos"),
             prefix: int = typer.Option(1, "--prefix"), horizon: int = typer.Option(8, "--horizon"),
             workers: int = typer.Option(2, "--workers", "-j")) -> None:
    """Score checkpoints in simulation (the sim-eval flow); trials already scored are not run again."""
    from flows.sim_eval import sim_eval as flow

    out = flow(checkpoint or None, task, trials, seed, videos=videos, prefix=prefix, horizon=horizon,
               workers=workers, max_seconds=max_seconds)
    print_rows(out["scores"], f"sim scores ({out['trials_run']} trials run)")


@real_eval.command("queue")
def queue(checkpoint: list[str] = typer.Option(..., "--checkpoint", "-c"),
          task: list[str] = typer.Option(["bottles"], "--task", "-t"), trials: int = typer.Option(10, "--trials")):
    """Queue real-robot trials until each checkpoint has TRIALS of them per task (a rerun adds none)."""
    from abc_core.eval.sim import scoring_sheet

    catalog = _catalog()
    for spec in task:
        try:
            items, limit = scoring_sheet(spec)
            for c in checkpoint:
                ids = catalog.queue_real_trials(c, spec, trials, items, limit)
                console.print(f"queued {len(ids)} more trials of {c} on {spec} ({trials} in all)")
        except (KeyError, ValueError) as e:
            fail(str(e).strip("'\""))


@real_eval.command("next")
def next_trial() -> None:
    """The next trial to run, with its rubric items and time limit."""
    trial = _catalog().next_real_trial()
    if trial is None:
        console.print("no queued real trials")
        return
    import json

    items = json.loads(trial["config"])["items"]
    console.print(f"trial {trial['trial_id']}\ncheckpoint {trial['checkpoint_id']}, task {trial['task']}, "
                  f"time limit {trial['time_limit_s']:.0f} s\nrubric items (points each):")
    for item, top in items.items():
        console.print(f"  {item}: 0..{top}")
    example = " ".join(f'--item "{i}=1"' for i in items)
    console.print(f"then: abc real-eval score {trial['trial_id']} {example} --operator NAME")


@real_eval.command("score")
def score(trial_id: str, item: list[str] = typer.Option([], "--item", "-i", help='"ITEM=POINTS", once per item'),
          operator: str | None = typer.Option(None, "--operator"),
          duration: float | None = typer.Option(None, "--duration", help="seconds the trial took")) -> None:
    """Enter a trial's rubric; a bad entry is refused whole, with the reason, and nothing is written."""
    _enter_score(_catalog(), trial_id, _points(item), operator, duration)


def _points(entries: list[str]) -> dict[str, int]:
    points = {}
    for entry in entries:
        name, sep, value = entry.rpartition("=")
        if not sep or not value.strip().lstrip("-").isdigit():
            fail(f"--item {entry!r}: expected ITEM=POINTS")
        if name.strip() in points:
            fail(f"--item {entry!r}: item {name.strip()!r} is given twice; give each item once")
        points[name.strip()] = int(value)
    return points


def _enter_score(catalog, trial_id: str, points: dict[str, int], operator: str | None, duration: float | None):
    from catalog import ScoreRejected

    try:
        result = catalog.score_real_trial(trial_id, points, operator, duration)
    except ScoreRejected as e:
        fail(str(e))
    console.print(f"{trial_id}: {result['score']}/{result['max_score']}"
                  f"{' (strict success)' if result['strict_success'] else ''}")


@real_eval.command("run")
def run_next(station: str = typer.Option("sim", "--station", help="sim (the simulated station's nodes)"),
             policy: str | None = typer.Option(None, "--policy", help="ws://HOST:PORT serving the trial's checkpoint "
                                               "(default: the checkpoint is loaded here)"),
             api_key: str | None = typer.Option(None, "--api-key", envvar="ABC_POLICY_API_KEY"),
             operator: str | None = typer.Option(None, "--operator", help="who ran and scores it"),
             seed: int | None = typer.Option(None, "--seed", help="sim: the scene (default: "
                                             f"{STATION_SEED + STATION_BLOCK} + the trial's number)"),
             item: list[str] = typer.Option([], "--item", "-i", help='"ITEM=POINTS" once per item (default: asked '
                                            "for, one item at a time)"),
             image_size: int = typer.Option(224, "--image-size")) -> None:
    """Run the next queued real trial through the deployment loop within its time limit, keep its recording with
    the trial, then take its rubric score."""
    import hashlib
    import json

    from abc_core.robot.run import local_policy, remote_policy, run_sim_station
    from abc_core.sim.tasks import make_task, parse_task

    if station != "sim":
        fail(f"station {station!r}: only 'sim' runs here (the YAM station needs its device nodes)")
    catalog = _catalog()
    trial = catalog.next_real_trial()
    if trial is None:
        console.print("no queued real trials")
        return
    trial_id, items = trial["trial_id"], json.loads(trial["config"])["items"]
    name, options = parse_task(trial["task"])
    prompt = make_task(name, **options).prompt
    folder = catalog.checkpoint(trial["checkpoint_id"])["path"]
    console.print(f"trial {trial_id}: {trial['task']}, time limit {trial['time_limit_s']:.0f} s")
    try:
        infer, _ = remote_policy(policy, prompt, api_key) if policy else local_policy(folder, prompt)
    except Exception as e:
        fail(f"trial {trial_id}: no policy for checkpoint {trial['checkpoint_id']}: {e}")
    tag = "trial-" + hashlib.sha1(trial_id.encode()).hexdigest()[:10]
    scene = STATION_SEED + STATION_BLOCK + trial["seed"] if seed is None else seed
    (episode,) = run_sim_station(trial["task"], [scene], infer,
                                 Workspace.from_env().data_dir / "real-eval", tag, image_size,
                                 trial["time_limit_s"], extra={"trial_id": trial_id})
    catalog.attach_rollout(trial_id, str(episode.folder))
    result = episode.result
    console.print(f"rollout: {episode.folder} ({result.stop_reason}, {len(result.steps)} steps)")
    duration = round(result.duration_s, 2)
    if item:
        _enter_score(catalog, trial_id, _points(item), operator, duration)
        return
    from catalog import ScoreRejected

    measured = episode.items or {}
    while True:
        console.print("rubric (points each; the default is what the simulator scored):")
        points = {i: typer.prompt(f"  {i} (0..{top})", type=int, default=measured.get(i)) for i, top in items.items()}
        try:
            scored = catalog.score_real_trial(trial_id, points, operator, duration)
            break
        except ScoreRejected as e:
            console.print(f"refused: {e}; enter it again")
    console.print(f"{trial_id}: {scored['score']}/{scored['max_score']}"
                  f"{' (strict success)' if scored['strict_success'] else ''}")


@real_eval.command("list")
def list_trials(status: str | None = typer.Option(None, "--status", help="queued or scored")) -> None:
    """Real trials and their scores."""
    print_rows(_catalog().real_trials(status), "real trials")


@report.callback()
def report_page(ctx: typer.Context,
                out: Path | None = typer.Option(None, "--out", help="default: $ABC_HOME/report")) -> None:
    """The workspace report: one HTML page with PNGs (hours of data, loss curves, scores, sim↔real, DAgger)."""
    if ctx.invoked_subcommand is not None:
        return
    from abc_core.report import write_report

    ws = Workspace.from_env().create()
    page = write_report(_catalog().workspace_summary(), out or ws.report_dir, str(ws.root))
    console.print(f"report: {page}")


@report.command("eval")
def report_eval(task: str | None = typer.Option(None, "--task", "-t"),
                out: Path | None = typer.Option(None, "--out", help="default: $ABC_HOME/evals/report")) -> None:
    """Sim vs real success and progress per checkpoint with Pearson/Spearman r, offline metrics vs success."""
    from abc_core.eval.report import eval_report

    out = out or Workspace.from_env().create().evals_dir / "report"
    result = eval_report(_catalog().checkpoint_table(task), out)
    print_rows(result["rows"], "checkpoints")
    print_rows([{"pair": k, **v} for k, v in result["correlations"].items()], "correlations")
    console.print(f"scatter plots: {result['plot']}")
