"""`abc data`: curate the catalog's data. Tasks: the canonical tasks with their variants and categories, the
normaliser's proposed merges, merges, separations and categories by hand or from an edited task map; every edit
is logged (`abc data edits`)."""

from __future__ import annotations

from pathlib import Path

import typer

from abc_cli.output import console, fail, print_rows
from abc_core.workspace import Workspace

app = typer.Typer(help=__doc__, no_args_is_help=True, add_completion=False)


def _catalog():
    from catalog import Catalog

    return Catalog(Workspace.from_env().create().catalog_path)


def _edit(action, *args):
    from catalog.taxonomy import TaxonomyError

    try:
        return action(*args)
    except TaxonomyError as e:
        fail(str(e))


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
