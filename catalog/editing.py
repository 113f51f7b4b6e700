"""Non-destructive dataset editing: drop and restore episodes, cut step ranges (trims, which training reads as
windows of the untouched cache), relabel prompts and subtasks, reassign operators, split and merge datasets.
Each edit runs in one transaction, is checked before it changes anything, and is logged in `edits` with what it
replaced. Episodes are chosen by a SQL predicate over `episodes` (run through the read-only query door) or
named as DATASET/EPISODE_ID."""

from __future__ import annotations

import json
from collections.abc import Sequence

import duckdb

from catalog.taxonomy import current_user, record_edit

Key = tuple[str, str]  # (dataset, episode_id)
MATCH = "{table}.dataset = k.dataset AND {table}.episode_id = k.episode_id"  # a row of the edit's episodes


class EditError(ValueError):
    """An edit that names an unknown episode or dataset, or would leave the catalog inconsistent."""


def kept_windows(num_steps: int, cuts: Sequence[tuple[int, int]]) -> list[tuple[int, int]]:
    """The step windows [start, stop) of an episode that its cuts leave, in order."""
    windows, at = [], 0
    for start, end in sorted(cuts):
        if start > at:
            windows.append((at, start))
        at = max(at, end)
    if at < num_steps:
        windows.append((at, num_steps))
    return windows


def parse_ranges(text: str) -> list[tuple[int, int | None]]:
    """"0:45,900:" -> [(0, 45), (900, None)]: step ranges, the end exclusive, an empty end the episode's end."""
    ranges = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        start, sep, end = part.partition(":")
        try:
            if not sep:
                raise ValueError
            ranges.append((int(start or 0), int(end) if end else None))
        except ValueError:
            raise EditError(f"step range {part!r}: expected START:END in steps (END exclusive, empty: to the end), "
                            "e.g. 0:45,900:") from None
    return ranges


class Editing:
    """The editing half of `Catalog` (which supplies `writer`, `query` and `rows`)."""

    # -- choosing episodes -------------------------------------------------------------------------------------
    def episode_keys(self, where: str | None = None, episodes: Sequence[str] = ()) -> list[Key]:
        """The episodes an edit applies to: those matching `where` (SQL over `episodes`) and those named
        DATASET/EPISODE_ID; a named episode that the catalog lacks, or a selection that matches nothing, is refused."""
        if not where and not episodes:
            raise EditError("choose the episodes: --where SQL or --episode DATASET/EPISODE_ID")
        keys: set[Key] = set()
        if where:
            keys |= set(self.query(f"SELECT dataset, episode_id FROM episodes WHERE {where}")[1])
            if not keys:
                raise EditError(f"no episode matches {where!r}")
        named = []
        for name in episodes:
            dataset, sep, episode_id = name.partition("/")
            if not sep or not episode_id:
                raise EditError(f"episode {name!r}: expected DATASET/EPISODE_ID")
            named.append((dataset, episode_id))
        if named:
            found = set(self.query("SELECT dataset, episode_id FROM episodes WHERE dataset || '/' || episode_id IN "
                                   "(SELECT unnest(?::VARCHAR[]))", [[f"{d}/{e}" for d, e in named]])[1])
            missing = [f"{d}/{e}" for d, e in named if (d, e) not in found]
            if missing:
                raise EditError(f"no episode {', '.join(missing)} in the catalog (`abc sql \"SELECT dataset, "
                                "episode_id FROM episodes\"` lists them)")
            keys |= set(named)
        return sorted(keys)

    @staticmethod
    def _keyed(con: duckdb.DuckDBPyConnection, keys: Sequence[Key]) -> None:
        con.execute("CREATE OR REPLACE TEMP TABLE edit_keys (dataset VARCHAR, episode_id VARCHAR)")
        con.executemany("INSERT INTO edit_keys VALUES (?, ?)", [list(k) for k in keys])

    def _update(self, kind: str, keys: Sequence[Key], column: str, value, target: str, by: str | None,
                extra: str = "", extra_params: Sequence = (), details: dict | None = None,
                first: tuple[str, list] | None = None) -> int:
        """Set one column of the episodes, logging each one's former value; `first`, a statement run before
        it in the same transaction."""
        with self.writer() as con:
            if first:
                con.execute(*first)
            self._keyed(con, keys)
            before = con.execute(f"SELECT e.dataset || '/' || e.episode_id, e.{column} FROM episodes e "
                                 "JOIN edit_keys USING (dataset, episode_id) ORDER BY 1").fetchall()
            con.execute(f"UPDATE episodes SET {column} = ?{extra}, updated_at = current_timestamp FROM edit_keys k "
                        f"WHERE {MATCH.format(table='episodes')}", [value, *extra_params])
            record_edit(con, kind, target, {column: value, **(details or {}), "episodes": len(keys),
                                            "before": dict(before)}, by or current_user())
        return len(keys)

    # -- edits ---------------------------------------------------------------------------------------------------
    def drop_episodes(self, keys: Sequence[Key], reason: str, target: str, by: str | None = None) -> int:
        """Leave episodes out of every view and selection (the rows, the source and the cache stay)."""
        if not reason:
            raise EditError("a drop needs a reason (--reason)")
        return self._update("drop", keys, "dropped", True, target, by, ", drop_reason = ?", [reason],
                            {"reason": reason})

    def restore_episodes(self, keys: Sequence[Key], target: str, by: str | None = None) -> int:
        return self._update("restore", keys, "dropped", False, target, by, ", drop_reason = NULL")

    def relabel_prompts(self, keys: Sequence[Key], prompt: str, target: str, by: str | None = None) -> int:
        return self._update("relabel-prompt", keys, "prompt", prompt, target, by)

    def reassign_operator(self, keys: Sequence[Key], operator: str, target: str, by: str | None = None) -> int:
        if not operator:
            raise EditError("an operator id cannot be empty")
        return self._update("reassign-operator", keys, "operator_id", operator, target, by, first=(
            "INSERT INTO operators (operator_id) VALUES (?) ON CONFLICT DO NOTHING", [operator]))

    def relabel_subtasks(self, keys: Sequence[Key], old: str, new: str, target: str, by: str | None = None) -> int:
        """Rename a subtask label in the episodes' annotations; returns the segments renamed."""
        if not new:
            raise EditError("a subtask label cannot be empty")
        with self.writer() as con:
            self._keyed(con, keys)
            (n,) = con.execute("SELECT count(*) FROM subtasks JOIN edit_keys USING (dataset, episode_id) "
                               "WHERE label = ?", [old]).fetchone()
            if n == 0:
                raise EditError(f"no subtask labelled {old!r} in the {len(keys)} episodes chosen")
            con.execute(f"UPDATE subtasks SET label = ? FROM edit_keys k WHERE label = ? AND "
                        f"{MATCH.format(table='subtasks')}", [new, old])
            record_edit(con, "relabel-subtask", target, {"from": old, "to": new, "episodes": len(keys),
                                                         "segments": n}, by or current_user())
        return n

    def cut_steps(self, ranges: dict[Key, list[tuple[int, int | None]]], target: str, by: str | None = None) -> int:
        """Cut step ranges out of episodes (what training reads; the cache is not rewritten). Every range must
        lie inside its episode and overlap neither another range nor an earlier cut, and an episode must keep
        a step; otherwise nothing is cut. Returns the steps cut."""
        with self.writer() as con:
            self._keyed(con, list(ranges))
            steps = dict(((d, e), n) for d, e, n in con.execute(
                "SELECT dataset, episode_id, num_steps FROM episodes JOIN edit_keys USING (dataset, episode_id)"
            ).fetchall())
            existing: dict[Key, list[tuple[int, int]]] = {}
            for d, e, s, t in con.execute("SELECT c.dataset, c.episode_id, start_step, end_step FROM episode_cuts c "
                                          "JOIN edit_keys USING (dataset, episode_id)").fetchall():
                existing.setdefault((d, e), []).append((s, t))
            problems, rows = [], []
            for key, wanted in ranges.items():
                name, n = f"{key[0]}/{key[1]}", steps.get(key)
                if n is None:
                    problems.append(f"{name}: " + ("no step count (not read yet)" if key in steps else
                                                   "not in the catalog"))
                    continue
                taken = sorted(existing.get(key, []))
                for start, end in wanted:
                    end = n if end is None else end
                    if not 0 <= start < end <= n:
                        problems.append(f"{name}: steps {start}:{end} are not inside its {n} steps")
                        continue
                    clash = next(((s, t) for s, t in taken if start < t and s < end), None)
                    if clash:
                        problems.append(f"{name}: steps {start}:{end} overlap the cut {clash[0]}:{clash[1]}")
                        continue
                    taken.append((start, end))
                    rows.append([*key, start, end])
                if not kept_windows(n, taken):
                    problems.append(f"{name}: the cuts would leave none of its {n} steps (drop it instead)")
            if problems:
                raise EditError("nothing cut; " + "; ".join(problems))
            con.executemany("INSERT INTO episode_cuts VALUES (?, ?, ?, ?)", rows)
            cuts: dict[str, list[list[int]]] = {}
            for d, e, start, end in rows:
                cuts.setdefault(f"{d}/{e}", []).append([start, end])
            record_edit(con, "cut", target, {"cuts": cuts, "episodes": len(ranges)}, by or current_user())
        return sum(t - s for _, _, s, t in rows)

    def uncut(self, keys: Sequence[Key], target: str, by: str | None = None) -> int:
        """Remove every cut of the episodes; returns the cuts removed."""
        with self.writer() as con:
            self._keyed(con, keys)
            before = con.execute("SELECT c.dataset || '/' || c.episode_id, start_step, end_step FROM episode_cuts c "
                                 "JOIN edit_keys USING (dataset, episode_id) ORDER BY ALL").fetchall()
            if not before:
                return 0
            con.execute(f"DELETE FROM episode_cuts USING edit_keys k WHERE {MATCH.format(table='episode_cuts')}")
            record_edit(con, "uncut", target, {"before": [list(b) for b in before], "episodes": len(keys)},
                        by or current_user())
        return len(before)

    def move_episodes(self, keys: Sequence[Key], into: str, target: str, by: str | None = None,
                      kind: str = "split") -> int:
        """Move episodes (their subtasks, cuts and checks) to dataset `into`, created like their own if new.
        Refused if they come from datasets of different formats, frame rates or format options (a re-encode reads
        a dataset's episodes with its options), or if `into` has an episode of the same id."""
        with self.writer() as con:
            self._keyed(con, keys)
            sources = con.execute("SELECT DISTINCT d.name, d.format, d.fps, d.options, d.val_fraction FROM datasets d "
                                  "JOIN edit_keys k ON k.dataset = d.name ORDER BY d.name").fetchall()
            dest = con.execute("SELECT name, format, fps, options, val_fraction FROM datasets WHERE name = ?",
                               [into]).fetchall()
            if all(name == into for name, *_ in sources):
                raise EditError(f"the episodes are in {into!r} already")
            kinds = {(f, fps, options) for _, f, fps, options, _ in sources + dest}
            if len(kinds) > 1:
                described = "; ".join(f"{n}: {f} at {fps:g} fps, options {options}" for n, f, fps, options, _ in
                                      sources + dest)
                raise EditError(f"datasets of different formats, frame rates or format options (a LeRobot "
                                f"feature mapping) cannot share {into!r} ({described})")
            clash = con.execute("SELECT k.dataset || '/' || k.episode_id FROM edit_keys k JOIN episodes e "
                                "ON e.dataset = ? AND e.episode_id = k.episode_id AND k.dataset <> ? ORDER BY 1",
                                [into, into]).fetchall()
            ids = [i for (i,) in con.execute("SELECT episode_id FROM edit_keys GROUP BY episode_id "
                                             "HAVING count(*) > 1").fetchall()]
            if clash or ids:
                raise EditError(f"episode ids would repeat in {into!r}: "
                                f"{', '.join([c for (c,) in clash] + ids)[:500]}")
            if not dest:
                _, fmt, fps, options, val_fraction = sources[0]
                con.execute("INSERT INTO datasets (name, format, root_uri, options, val_fraction, fps) "
                            "VALUES (?, ?, NULL, ?, ?, ?)", [into, fmt, options, val_fraction, fps])
            for table in ("episodes", "subtasks", "episode_cuts", "episode_quality"):
                con.execute(f"UPDATE {table} SET dataset = ? FROM edit_keys k WHERE {MATCH.format(table=table)}",
                            [into])
            record_edit(con, kind, target, {"into": into, "from": [s[0] for s in sources],
                                            "episodes": [f"{d}/{e}" for d, e in keys]}, by or current_user())
        return len(keys)

    def merge_datasets(self, names: Sequence[str], into: str, by: str | None = None) -> int:
        known = {r["name"] for r in self.rows("SELECT name FROM datasets")}
        missing = [n for n in names if n not in known]
        if missing:
            raise EditError(f"no dataset {', '.join(map(repr, missing))} in the catalog "
                            f"(known: {', '.join(sorted(known))})")
        keys = [(r["dataset"], r["episode_id"]) for r in self.rows(
            "SELECT dataset, episode_id FROM episodes WHERE dataset IN (SELECT unnest(?::VARCHAR[])) AND dataset <> ?",
            [list(names), into])]
        if not keys:
            raise EditError(f"datasets {', '.join(names)} hold no episodes to merge into {into!r}")
        return self.move_episodes(keys, into, ",".join(names), by, kind="merge")

    # -- what a run selected -------------------------------------------------------------------------------------
    def record_run_episodes(self, run_id: str, data: dict[str, list[dict]]) -> None:
        """The episode windows a run trains and validates on, as it selected them (kept from its first start)."""
        with self.writer() as con:
            if con.execute("SELECT 1 FROM run_episodes WHERE run_id = ? LIMIT 1", [run_id]).fetchone():
                return
            rows = [[run_id, i, split, r["dataset"], r["episode_id"], r["cache_uri"], r["num_steps"],
                     r.get("start", 0), r.get("stop"), r.get("prompt"), r.get("operator_id"),
                     json.dumps(list(r.get("subtasks", ()))), r.get("part")]
                    for split in ("train", "val") for i, r in enumerate(data.get(split, ()))]
            if rows:
                con.executemany("INSERT INTO run_episodes VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)", rows)

    def run_episodes(self, run_id: str) -> dict[str, list[dict]]:
        """What `record_run_episodes` kept, as `select_episodes` rows in the run's order: the same data, whatever
        was edited since."""
        rows = self.rows("SELECT * FROM run_episodes WHERE run_id = ? ORDER BY split, ordinal", [run_id])
        if not rows:
            raise EditError(f"no recorded selection of run {run_id!r}")
        out: dict[str, list[dict]] = {"train": [], "val": []}
        for r in rows:
            ref = {"cache_uri": r["cache_uri"], "dataset": r["dataset"], "episode_id": r["episode_id"],
                   "num_steps": r["num_steps"], "prompt": r["prompt"] or "", "operator_id": r["operator_id"],
                   "subtasks": tuple(map(tuple, json.loads(r["subtasks"] or "[]"))), "start": r["start_step"],
                   "stop": r["stop_step"]}
            if r["part"]:
                ref["part"] = r["part"]
            out[r["split"]].append(ref)
        return out
