"""The catalog's task taxonomy: which canonical task each task name of the data counts as, and each canonical
task's category (one of the paper's seven). New names join a task with the same normal form (`task_key`) when
they are ingested; users merge, separate and categorize tasks, one by one or from an edited task map, and every
such edit is logged in `edits` with what it replaced."""

from __future__ import annotations

import csv
import getpass
import json
import os
from collections.abc import Sequence
from pathlib import Path

import duckdb

from catalog.task_names import task_key

NORMALISER = "normaliser"
MAP_COLUMNS = ("task", "canonical", "category")


class TaxonomyError(ValueError):
    """A taxonomy edit that names an unknown task or category, or would leave a task map inconsistent."""


def current_user() -> str:
    """Who an edit is recorded as: $ABC_USER, else the login name."""
    return os.environ.get("ABC_USER") or getpass.getuser()


def record_edit(con: duckdb.DuckDBPyConnection, kind: str, target: str, details: dict, by: str) -> None:
    con.execute("INSERT INTO edits (kind, target, details, applied_by) VALUES (?, ?, ?, ?)",
                [kind, target, json.dumps(details, default=str), by])


def fill_task_keys(con: duckdb.DuckDBPyConnection) -> None:
    """Give every task row its normal form (rows from before the taxonomy migration have none)."""
    names = [n for (n,) in con.execute("SELECT name FROM tasks WHERE name_key IS NULL").fetchall()]
    if names:
        con.executemany("UPDATE tasks SET name_key = ? WHERE name = ?", [[task_key(n), n] for n in names])


def add_task(con: duckdb.DuckDBPyConnection, name: str, category: str | None, prompt: str | None) -> None:
    """Record a task name an episode uses. A new name joins the oldest task with its normal form (the normaliser
    merged it: `abc data tasks` shows it, `abc data separate-task` undoes it). The category given at ingest goes
    to the canonical task when it has none yet; a category already set (at an earlier ingest or by an edit) is
    kept."""
    if category is not None:
        check_category(con, category)
    known = con.execute("SELECT canonical FROM tasks WHERE name = ?", [name]).fetchone()
    if known is None:
        key = task_key(name)
        found = con.execute("SELECT canonical FROM tasks WHERE name_key = ? ORDER BY added_at, name LIMIT 1",
                            [key]).fetchone()
        canonical = found[0] if found else name
        con.execute("INSERT INTO tasks (name, category, prompt, canonical, name_key, merged_by, added_at) "
                    "VALUES (?, ?, ?, ?, ?, ?, current_timestamp)",
                    [name, None if found else category, prompt, canonical, key, NORMALISER if found else None])
    else:
        canonical = known[0]
        con.execute("UPDATE tasks SET prompt = coalesce(prompt, ?) WHERE name = ?", [prompt, name])
    if category is not None:
        con.execute("UPDATE tasks SET category = coalesce(category, ?) WHERE name = ?", [category, canonical])


def check_category(con: duckdb.DuckDBPyConnection, category: str) -> None:
    names = [n for (n,) in con.execute("SELECT name FROM task_categories ORDER BY name").fetchall()]
    if category not in names:
        raise TaxonomyError(f"unknown task category {category!r}: expected one of {', '.join(names)}")


def _canonical_of(con: duckdb.DuckDBPyConnection, name: str) -> str:
    row = con.execute("SELECT canonical FROM tasks WHERE name = ?", [name]).fetchone()
    if row is None:
        near = [n for (n,) in con.execute("SELECT name FROM tasks WHERE name_key = ? ORDER BY name",
                                          [task_key(name)]).fetchall()]
        hint = f" (same normal form: {', '.join(map(repr, near))})" if near else " (`abc data tasks` lists them)"
        raise TaxonomyError(f"no task {name!r} in the catalog{hint}")
    return row[0]


def _categorize(con: duckdb.DuckDBPyConnection, task: str, category: str, by: str) -> str:
    check_category(con, category)
    canonical = _canonical_of(con, task)
    (before,) = con.execute("SELECT category FROM tasks WHERE name = ?", [canonical]).fetchone()
    if before != category:
        con.execute("UPDATE tasks SET category = ? WHERE name = ?", [category, canonical])
        record_edit(con, "categorize", canonical, {"category": category, "before": before}, by)
    return canonical


def _move(con: duckdb.DuckDBPyConnection, names: list[str], canonical: str, before: str, by: str) -> None:
    con.execute("UPDATE tasks SET canonical = ?, merged_by = ? WHERE name IN (SELECT unnest(?::VARCHAR[]))",
                [canonical, by, names])
    record_edit(con, "merge-tasks", canonical, {"names": names, "before": before}, by)


def _separate(con: duckdb.DuckDBPyConnection, name: str, before: str, by: str) -> None:
    (category,) = con.execute("SELECT category FROM tasks WHERE name = ?", [before]).fetchone()
    con.execute("UPDATE tasks SET canonical = name, merged_by = ?, category = coalesce(category, ?) WHERE name = ?",
                [by, category, name])
    record_edit(con, "separate-task", name, {"before": before}, by)


class Taxonomy:
    """The taxonomy half of `Catalog` (which supplies `writer` and `rows`)."""

    def check_category(self, category: str) -> None:
        """Refuse a category that is not one of the catalog's (before an ingest starts)."""
        with self.reader() as con:
            check_category(con, category)

    def task_variants(self) -> list[dict]:
        return self.rows("SELECT * FROM task_variants")

    def categorize(self, task: str, category: str, by: str | None = None) -> str:
        """Put a task (by any of its names) in a category; returns the canonical task."""
        with self.writer() as con:
            return _categorize(con, task, category, by or current_user())

    def merge_tasks(self, variants: Sequence[str], into: str, by: str | None = None) -> str:
        """Count `variants` (with the names already merged into them) as the task `into` counts as; returns that
        canonical task."""
        by = by or current_user()
        with self.writer() as con:
            target = _canonical_of(con, into)
            for variant in variants:
                old = _canonical_of(con, variant)
                if old == target:
                    continue
                moved = [variant] if old != variant else [n for (n,) in con.execute(
                    "SELECT name FROM tasks WHERE canonical = ? ORDER BY name", [old]).fetchall()]
                _move(con, moved, target, old, by)
        return target

    def separate_task(self, variant: str, by: str | None = None) -> None:
        """Make a merged name a task of its own again, in its former task's category; the normaliser leaves it so."""
        with self.writer() as con:
            old = _canonical_of(con, variant)
            if old == variant:
                raise TaxonomyError(f"{variant!r} is already a task of its own; to move its variants, merge them "
                                    "into another task")
            _separate(con, variant, old, by or current_user())

    def proposed_merges(self) -> list[dict]:
        """Canonical tasks that share a normal form and were not kept apart by a user: each group with the task
        they would count as (the oldest) and the others."""
        return self.rows("""
            WITH canon AS (
                SELECT name, name_key, added_at FROM tasks
                WHERE canonical = name AND (merged_by IS NULL OR merged_by = 'normaliser'))
            SELECT name_key AS key, arg_min(name, (added_at, name)) AS into,
                   list(name ORDER BY added_at, name)[2:] AS variants
            FROM canon GROUP BY name_key HAVING count(*) > 1 ORDER BY key""")

    def apply_proposed_merges(self) -> list[dict]:
        proposals = self.proposed_merges()
        for p in proposals:
            self.merge_tasks(p["variants"], p["into"], by=NORMALISER)
        return proposals

    # -- the task map: one editable file -----------------------------------------------------------------------
    def write_task_map(self, path: Path) -> int:
        """Every task name with the task it counts as and that task's category, as CSV (edit it, read it back)."""
        rows = self.rows("SELECT t.name AS task, t.canonical, c.category FROM tasks t "
                         "LEFT JOIN tasks c ON c.name = t.canonical ORDER BY t.canonical, t.name")
        tmp = path.with_name(f".tmp-{path.name}")
        with tmp.open("w", newline="") as f:
            writer = csv.DictWriter(f, MAP_COLUMNS)
            writer.writeheader()
            writer.writerows(rows)
        tmp.replace(path)
        return len(rows)

    def read_task_map(self, path: Path, by: str | None = None) -> dict[str, int]:
        """Apply an edited task map in one transaction: merges and separations where `canonical` changed,
        categories where `category` did; a task left out keeps what it has. All of it is checked first (every
        task and category known, each canonical task counting as itself, one category per canonical task), and
        nothing is applied if any row is wrong."""
        try:
            with path.open(newline="") as f:
                reader = csv.DictReader(f)
                if tuple(reader.fieldnames or ()) != MAP_COLUMNS:
                    raise TaxonomyError(f"{path}: columns {reader.fieldnames}, expected {list(MAP_COLUMNS)}")
                wanted = [(i, {k: (r[k] or "").strip() for k in MAP_COLUMNS}) for i, r in enumerate(reader, 2)]
        except (OSError, UnicodeDecodeError, csv.Error) as e:
            raise TaxonomyError(f"{path}: cannot read the task map ({e})") from e
        by = by or current_user()
        with self.writer() as con:
            current = dict(con.execute("SELECT name, canonical FROM tasks").fetchall())
            categories = {n for (n,) in con.execute("SELECT name FROM task_categories").fetchall()}
            problems, targets, category_of, lines = [], {}, {}, {}
            for line, r in wanted:
                if r["task"] not in current:
                    problems.append(f"line {line}: no task {r['task']!r} in the catalog")
                    continue
                if r["task"] in lines:
                    problems.append(f"lines {lines[r['task']]} and {line}: task {r['task']!r} twice")
                    continue
                lines[r["task"]] = line
                canonical = targets[r["task"]] = r["canonical"] or r["task"]
                if canonical not in current:
                    problems.append(f"line {line}: no task {canonical!r} in the catalog to count {r['task']!r} as")
                    continue
                if not r["category"] or canonical != r["task"] and canonical != current[r["task"]]:
                    continue  # a moved name's category cell is its old task's: the new task's own row decides
                if r["category"] not in categories:
                    problems.append(f"line {line}: unknown category {r['category']!r} (one of "
                                    f"{', '.join(sorted(categories))})")
                elif category_of.setdefault(canonical, r["category"]) != r["category"]:
                    problems.append(f"line {line}: task {canonical!r} given two categories, "
                                    f"{category_of[canonical]!r} and {r['category']!r}")
            final = current | targets
            problems += [f"{t!r} counts as {c!r}, which counts as {final[c]!r}: a task counts as a task of its own"
                         for t, c in sorted(final.items()) if c in final and final[c] != c]
            if problems:
                raise TaxonomyError(f"{path}: nothing applied; " + "; ".join(problems))
            changed = {"merged": 0, "separated": 0, "categorized": 0}
            for task, canonical in targets.items():
                if current[task] == canonical:
                    continue
                if canonical == task:
                    _separate(con, task, current[task], by)
                    changed["separated"] += 1
                else:
                    _move(con, [task], canonical, current[task], by)
                    changed["merged"] += 1
            for canonical, category in category_of.items():
                before = con.execute("SELECT category FROM tasks WHERE name = ?", [canonical]).fetchone()[0]
                if before != category:
                    _categorize(con, canonical, category, by)
                    changed["categorized"] += 1
        return changed
