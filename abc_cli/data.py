"""`abc data`: curate the catalog's data. Tasks: the canonical tasks with their variants and categories, the
normaliser's proposed merges, merges, separations and categories by hand or from an edited task map. Episodes:
drop and restore, trim, relabel, reassign, split and merge datasets, none of it rewriting a source or the cache.
Every edit is logged (`abc data edits`)."""

from __future__ import annotations

from pathlib import Path

import typer

from abc_cli.output import EXIT_SOME_FAILED, console, fail, print_rows
from abc_core.workspace import Workspace
from catalog.editing import parse_ranges

app = typer.Typer(help=__doc__, no_args_is_help=True, add_completion=False)


def _catalog():
    from catalog import Catalog

    return Catalog(Workspace.from_env().create().catalog_path)


def _edit(action, *args):
    """Run an edit; a refused one ends the command with its reason (nothing was changed)."""
    import duckdb

    from catalog import ReadOnlyViolation

    try:
        return action(*args)
    except (ValueError, ReadOnlyViolation, duckdb.Error) as e:  # an edit's refusals are ValueErrors
        fail(str(e))


WHERE_OPT = typer.Option(None, "--where", help="SQL predicate over the episodes table")
EPISODE_OPT = typer.Option([], "--episode", "-e", help="DATASET/EPISODE_ID (repeatable)")


def _chosen(where: str | None, episode: list[str]) -> tuple[object, list, str]:
    """The catalog, the episodes an edit applies to, and how they were chosen (the log's target)."""
    catalog = _catalog()
    keys = _edit(catalog.episode_keys, where, episode)
    return catalog, keys, " OR ".join(filter(None, [where and f"({where})", *episode]))


def _cached(catalog, keys) -> dict:
    """The episodes' rows, all of which must have a training cache (what --idle and view read)."""
    rows = {(r["dataset"], r["episode_id"]): r for r in catalog.rows(
        "SELECT dataset, episode_id, cache_uri, prompt, source_uri, source_format FROM episodes "
        "WHERE cache_uri IS NOT NULL")}
    missing = [f"{d}/{e}" for d, e in keys if (d, e) not in rows]
    if missing:
        fail(f"no training cache for {', '.join(missing[:20])} yet (`abc reencode` writes it)")
    return rows


@app.command()
def tasks(variants: bool = typer.Option(False, "--variants", help="every task name and the task it counts as"),
          proposals: bool = typer.Option(False, "--proposals", help="the normaliser's merges not yet made"),
          apply: bool = typer.Option(False, "--apply", help="make the proposed merges")) -> None:
    """Canonical tasks with their category, variants, episodes and hours."""
    catalog = _catalog()
    if proposals or apply:
        found = catalog.apply_proposed_merges() if apply else catalog.proposed_merges()
        for p in found:
            p["variants"] = "; ".join(p["variants"])
        print_rows(found, title=("merged" if apply else "proposed merges") + f" ({len(found)})")
        return
    print_rows(catalog.task_variants() if variants else catalog.view("hours_by_task"),
               title="task names" if variants else "tasks")


@app.command()
def categories() -> None:
    """The task categories (the ABC paper's seven) with their tasks and hours."""
    catalog = _catalog()
    print_rows(catalog.rows("SELECT k.name AS category, k.title, k.description, coalesce(h.tasks, 0) AS tasks, "
                            "coalesce(h.hours, 0) AS hours FROM task_categories k LEFT JOIN hours_by_category h "
                            "ON h.category = k.name ORDER BY hours DESC, k.name"), title="categories")


@app.command()
def categorize(task: str = typer.Argument(..., help="a task, by any of its names"),
               category: str = typer.Argument(..., help="one of `abc data categories`")) -> None:
    """Put a task in a category."""
    canonical = _edit(_catalog().categorize, task, category)
    console.print(f"{canonical}: {category}")


@app.command("merge-tasks")
def merge_tasks(variants: list[str] = typer.Argument(..., help="task names to count as the other task"),
                into: str = typer.Option(..., "--into", help="the task they count as")) -> None:
    """Count task names (and their variants) as one task."""
    canonical = _edit(_catalog().merge_tasks, variants, into)
    console.print(f"{', '.join(variants)} -> {canonical}")


@app.command("separate-task")
def separate_task(name: str = typer.Argument(..., help="a merged task name")) -> None:
    """Make a merged task name a task of its own again (the normaliser will not merge it back)."""
    _edit(_catalog().separate_task, name)
    console.print(f"{name}: a task of its own")


@app.command("task-map")
def task_map(write: Path | None = typer.Option(None, "--write", help="write the map as CSV (task,canonical,"
                                               "category) to edit"),
             read: Path | None = typer.Option(None, "--read", help="apply an edited map (all of it or nothing)"),
             ) -> None:
    """The task map as an editable file: which task each name counts as, and each task's category."""
    if (write is None) == (read is None):
        fail("give --write FILE or --read FILE")
    catalog = _catalog()
    if write is not None:
        console.print(f"{write}: {catalog.write_task_map(write)} task names")
    else:
        changed = _edit(catalog.read_task_map, read)
        console.print(", ".join(f"{v} {k}" for k, v in changed.items()))


@app.command()
def edits(limit: int = typer.Option(50, "--limit", help="the newest N")) -> None:
    """The edit log: what was changed, by whom and when."""
    print_rows(_catalog().rows("SELECT edit_id, applied_at, applied_by, kind, target, details FROM edits "
                               "ORDER BY edit_id DESC LIMIT ?", [limit]), title="edits")


@app.command()
def drop(where: str | None = WHERE_OPT, episode: list[str] = EPISODE_OPT,
         reason: str = typer.Option(..., "--reason", help="why (kept with the episode and in the log)")) -> None:
    """Leave episodes out of every view, selection and training run (`abc data restore` brings them back)."""
    catalog, keys, target = _chosen(where, episode)
    console.print(f"dropped {_edit(catalog.drop_episodes, keys, reason, target)} episodes")


@app.command()
def restore(where: str | None = WHERE_OPT, episode: list[str] = EPISODE_OPT) -> None:
    """Bring dropped episodes back."""
    catalog, keys, target = _chosen(where, episode)
    console.print(f"restored {_edit(catalog.restore_episodes, keys, target)} episodes")


@app.command()
def trim(where: str | None = WHERE_OPT, episode: list[str] = EPISODE_OPT,
         ranges: str | None = typer.Option(None, "--ranges", help="steps to cut, e.g. 0:45,900: (end exclusive)"),
         idle: bool = typer.Option(False, "--idle", help="cut each episode's idle head and tail"),
         tolerance: float = typer.Option(0.01, "--tolerance", help="--idle: the largest action change (rad or "
                                         "gripper fraction) that is still idle"),
         undo: bool = typer.Option(False, "--undo", help="remove the episodes' cuts")) -> None:
    """Cut step ranges out of episodes: training reads the windows that are left, from the untouched cache."""
    if sum([ranges is not None, idle, undo]) != 1:
        fail("give one of --ranges, --idle or --undo")
    catalog, keys, target = _chosen(where, episode)
    if undo:
        console.print(f"removed {_edit(catalog.uncut, keys, target)} cuts")
        return
    if ranges is not None:
        wanted = _edit(lambda: {k: parse_ranges(ranges) for k in keys})
    else:
        cut = {(r["dataset"], r["episode_id"]) for r in catalog.rows("SELECT DISTINCT dataset, episode_id FROM "
                                                                     "episode_cuts")}
        if cut & set(keys):
            console.print(f"{len(cut & set(keys))} episodes have cuts already and are left as they are "
                          "(`--undo` first to trim them again)")
        wanted = _idle_cuts(catalog, [k for k in keys if k not in cut], tolerance)
    if not any(wanted.values()):
        console.print("nothing to cut")
        return
    console.print(f"cut {_edit(catalog.cut_steps, {k: v for k, v in wanted.items() if v}, target)} steps of "
                  f"{sum(bool(v) for v in wanted.values())} episodes")


def _idle_cuts(catalog, keys, tolerance: float) -> dict:
    from tqdm import tqdm

    from abc_core import layout
    from abc_core.data.idle import active_window
    from abc_core.video.cache import CacheEpisode

    rows = _cached(catalog, keys)
    wanted = {}
    for key in tqdm(keys, desc="idle heads and tails", unit="ep"):
        actions = CacheEpisode(rows[key]["cache_uri"]).states_actions()[:, layout.DIM:]
        start, stop = active_window(actions, tolerance)
        if stop <= start:
            fail(f"{key[0]}/{key[1]}: never moves by more than {tolerance} (drop it instead)")
        wanted[key] = [(0, start)] * (start > 0) + [(stop, None)] * (stop < len(actions))
    return wanted


@app.command()
def relabel(where: str | None = WHERE_OPT, episode: list[str] = EPISODE_OPT,
            prompt: str | None = typer.Option(None, "--prompt", help="the new instruction"),
            subtask: str | None = typer.Option(None, "--subtask", help="OLD=NEW: rename a subtask label")) -> None:
    """Relabel episodes' prompts, or rename a subtask label in them."""
    if (prompt is None) == (subtask is None):
        fail("give --prompt TEXT or --subtask OLD=NEW")
    catalog, keys, target = _chosen(where, episode)
    if prompt is not None:
        console.print(f"relabelled {_edit(catalog.relabel_prompts, keys, prompt, target)} episodes")
        return
    old, sep, new = subtask.partition("=")
    if not sep:
        fail(f"--subtask {subtask!r}: expected OLD=NEW")
    console.print(f"renamed {_edit(catalog.relabel_subtasks, keys, old, new, target)} subtask segments")


@app.command()
def reassign(where: str | None = WHERE_OPT, episode: list[str] = EPISODE_OPT,
             operator: str = typer.Option(..., "--operator", help="the operator id the episodes are by")) -> None:
    """Reassign episodes to an operator."""
    catalog, keys, target = _chosen(where, episode)
    console.print(f"reassigned {_edit(catalog.reassign_operator, keys, operator, target)} episodes")


@app.command()
def split(dataset: str = typer.Argument(..., help="the dataset to split"),
          where: str = typer.Option(..., "--where", help="SQL predicate: the episodes that move"),
          into: str = typer.Option(..., "--into", help="the dataset they move to (created if new)")) -> None:
    """Move part of a dataset to another."""
    from abc_core.episode import check_id

    _edit(check_id, "dataset", into)
    catalog = _catalog()
    keys = [k for k in _edit(catalog.episode_keys, where) if k[0] == dataset]
    if not keys:
        fail(f"no episode of dataset {dataset!r} matches {where!r}")
    console.print(f"moved {_edit(catalog.move_episodes, keys, into, f'{dataset}: {where}')} episodes to {into}")


@app.command()
def merge(datasets: list[str] = typer.Argument(..., help="the datasets to merge"),
          into: str = typer.Option(..., "--into", help="the dataset they become (one of them, or new)")) -> None:
    """Merge datasets into one (same format and frame rate, no episode id twice)."""
    from abc_core.episode import check_id

    _edit(check_id, "dataset", into)
    console.print(f"moved {_edit(_catalog().merge_datasets, datasets, into)} episodes to {into}")


@app.command()
def check(dataset: str | None = typer.Option(None, "--dataset", "-d", help="default: every dataset"),
          recheck: bool = typer.Option(False, "--recheck", help="check the episodes checked before again"),
          limit: int = typer.Option(30, "--limit", help="flagged episodes listed"),
          workers: int = typer.Option(2, "--workers", "-j", help="episodes checked at once")) -> None:
    """Quality checks of the indexed episodes (frozen cameras, joint limits, velocity spikes, grippers, idle share;
    the duration against the task's in the `episode_flags` view). prepare-data runs them too."""
    from flows.quality import quality
    from tasks.fanout import on_runner

    result = on_runner(quality, workers=workers)(dataset, recheck)
    console.print(f"checked {result['checked']} episodes, {result['failed']} failed")
    flagged = _catalog().rows(
        "SELECT dataset, episode_id, canonical_task AS task, flags, frozen_steps, frozen_camera, out_of_range, "
        "round(max_joint_speed, 2) AS max_speed, round(idle_fraction, 2) AS idle, round(duration_z, 1) AS duration_z "
        f"FROM episode_flags WHERE len(flags) > 0 {'AND dataset = ?' if dataset else ''} "
        "ORDER BY len(flags) DESC, dataset, episode_id LIMIT ?", [*([dataset] if dataset else []), limit])
    for r in flagged:
        r["flags"] = ", ".join(r["flags"])
    print_rows(flagged, title="flagged episodes (`abc sql \"SELECT * FROM episode_flags\"` has them all)")
    if result["failed"]:
        fail(f"{result['failed']} episodes could not be checked (`abc status` lists why)", EXIT_SOME_FAILED)


def view(episode: list[str] = typer.Argument(None, help="DATASET/EPISODE_ID ..."),
         where: str | None = WHERE_OPT,
         out: Path | None = typer.Option(None, "--out", "-o", help="the .rrd file (default: $ABC_HOME/views/...)"),
         spawn: bool = typer.Option(False, "--spawn", help="open the Rerun viewer instead of (or beside) a file")):
    """Episodes as a Rerun recording: cameras, joint states and actions, subtasks, cuts, interventions, quality."""
    try:
        from abc_core.data.view import ViewEpisode, write_recording
    except ImportError:
        fail("abc view needs the Rerun SDK: pip install -e '.[view]'")
    from abc_core.formats.recorder import interventions
    from abc_core.formats.source import source_path

    catalog, keys, _ = _chosen(where, episode or [])
    rows = _cached(catalog, keys)
    quality = {(r["dataset"], r["episode_id"]): r for r in catalog.rows("SELECT * FROM episode_quality")}
    episodes = []
    for key in keys:
        row = rows[key]
        subtasks = catalog.rows("SELECT start_step, end_step, label FROM subtasks WHERE dataset = ? AND "
                                "episode_id = ? ORDER BY start_step", list(key))
        cuts = catalog.rows("SELECT start_step, end_step FROM episode_cuts WHERE dataset = ? AND episode_id = ?",
                            list(key))
        flags = None
        if row["source_format"] == "recorder":  # DAgger rollouts record who had control per step
            flags = interventions(source_path(row["source_uri"])[0])
        q = {k: v for k, v in quality.get(key, {}).items() if k not in ("dataset", "episode_id")}
        episodes.append(ViewEpisode(row["cache_uri"], *key, row["prompt"] or "",
                                    tuple((s["start_step"], s["end_step"], s["label"]) for s in subtasks),
                                    tuple((c["start_step"], c["end_step"]) for c in cuts), flags, q))
    if out is None and not spawn:
        name = keys[0][1] if len(keys) == 1 else f"{len(keys)}-episodes"
        out = Workspace.from_env().root / "views" / f"{keys[0][0]}-{name}.rrd"
    write_recording(episodes, out, spawn)
    console.print(f"{len(episodes)} episodes" + (f" in {out}" if out else "") + (" (viewer spawned)" if spawn else ""))
