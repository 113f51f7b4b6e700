"""Access to the catalog file. DuckDB lets one process hold the file for writing, so every write opens, writes and
closes, retrying while another process holds the lock; reads open read-only."""

from __future__ import annotations

import json
import math
import random
import re
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import duckdb

from catalog.editing import Editing, kept_windows
from catalog.taxonomy import Taxonomy, add_task, fill_task_keys

MIGRATIONS = Path(__file__).parent / "migrations"
TAXONOMY_MIGRATION = 5
VIEWS = ("hours_by_task", "hours_by_category", "hours_by_operator", "annotated_hours", "usable_episodes",
         "task_variants", "episode_flags", "label_maps", "checkpoint_scores", "checkpoint_lineage")
# DuckDB refuses a read-only and a read-write connection to one file in the same process, and threads of one
# process (Prefect's thread pool) would otherwise meet that way: connections of this process take turns.
_PROCESS_LOCK = threading.RLock()


class CatalogLocked(RuntimeError):
    pass


class ReadOnlyViolation(RuntimeError):
    pass


#: the free-form query door (`Catalog.query`, `abc sql`) opens the catalog with no way out of it
QUERY_CONFIG = {"enable_external_access": False, "lock_configuration": True, "autoinstall_known_extensions": False,
                "autoload_known_extensions": False}
READ_STATEMENTS = ("SELECT", "EXPLAIN")


class ScoreRejected(ValueError):
    """A real-robot score that cannot be taken (unknown trial, scored twice, an item out of range)."""


@dataclass(frozen=True)
class EpisodeRow:
    dataset: str
    episode_id: str
    task: str | None
    operator_id: str | None
    prompt: str | None
    collected_at: datetime | None
    duration_s: float | None
    num_steps: int | None
    source_uri: str
    source_format: str
    subtasks: Sequence[tuple[int, int, str]] = ()


def _among(column: str, values: Sequence[str] | None) -> tuple[str, list]:
    """A WHERE clause keeping rows whose `column` is one of `values` (an empty list keeps none; None, all)."""
    if values is None:
        return "", []
    return f"WHERE {column} IN (SELECT unnest(?::VARCHAR[]))", [list(values)]


def _is_lock_error(e: Exception) -> bool:
    return "lock" in str(e).lower() and ("could not set" in str(e).lower() or "conflicting" in str(e).lower())


class Catalog(Taxonomy, Editing):
    def __init__(self, path: Path, lock_timeout_s: float = 120.0):
        self.path = Path(path)
        self.lock_timeout_s = lock_timeout_s

    # -- connections -------------------------------------------------------------------------------------------
    def _connect(self, read_only: bool, config: dict | None = None) -> duckdb.DuckDBPyConnection:
        deadline = time.monotonic() + self.lock_timeout_s
        delay = 0.02
        while True:
            try:
                return duckdb.connect(str(self.path), read_only=read_only, config=config or {})
            except duckdb.IOException as e:
                if not _is_lock_error(e) or time.monotonic() > deadline:
                    if _is_lock_error(e):
                        raise CatalogLocked(f"{self.path}: still locked by another process after "
                                            f"{self.lock_timeout_s:.0f} s ({e})") from e
                    raise
                time.sleep(delay * (0.5 + random.random()))
                delay = min(delay * 2, 1.0)

    @contextmanager
    def writer(self) -> Iterator[duckdb.DuckDBPyConnection]:
        """A connection inside one transaction: committed on success, rolled back on error, then closed."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with _PROCESS_LOCK:
            con = self._connect(read_only=False)
            try:
                self._migrate(con)
                con.begin()
                try:
                    yield con
                    con.commit()
                except BaseException:
                    con.rollback()
                    raise
            finally:
                con.close()

    @contextmanager
    def reader(self, config: dict | None = None) -> Iterator[duckdb.DuckDBPyConnection]:
        if not self.path.exists():
            self.migrate()
        with _PROCESS_LOCK:
            con = self._connect(read_only=True, config=config)
            try:
                yield con
            finally:
                con.close()

    # -- schema ------------------------------------------------------------------------------------------------
    def migrate(self) -> list[int]:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with _PROCESS_LOCK:
            con = self._connect(read_only=False)
            try:
                return self._migrate(con)
            finally:
                con.close()

    @staticmethod
    def _migrate(con: duckdb.DuckDBPyConnection) -> list[int]:
        con.execute("CREATE TABLE IF NOT EXISTS schema_migrations (version INTEGER PRIMARY KEY, name VARCHAR, "
                    "applied_at TIMESTAMP DEFAULT current_timestamp)")
        done = {v for (v,) in con.execute("SELECT version FROM schema_migrations").fetchall()}
        applied = []
        for file in sorted(MIGRATIONS.glob("*.sql")):
            version = int(re.match(r"(\d+)_", file.name).group(1))
            if version in done:
                continue
            con.begin()
            con.execute(file.read_text())
            con.execute("INSERT INTO schema_migrations (version, name) VALUES (?, ?)", [version, file.stem])
            con.commit()
            applied.append(version)
        if TAXONOMY_MIGRATION in applied:  # the normal forms of the task names it found are computed here
            fill_task_keys(con)
        return applied

    def schema_version(self) -> int:
        with self.reader() as con:
            return con.execute("SELECT coalesce(max(version), 0) FROM schema_migrations").fetchone()[0]

    # -- queries -----------------------------------------------------------------------------------------------
    def query(self, sql: str, params: Sequence | None = None) -> tuple[list[str], list[tuple]]:
        """Run one SELECT (or EXPLAIN) on a connection that can change nothing: the catalog read-only, no file
        system or network access (no COPY, EXPORT, read_text or glob of any file, no INSTALL or LOAD), settings
        locked. Anything else is refused with `ReadOnlyViolation`, before it runs."""
        with self.reader(QUERY_CONFIG) as con:
            statements = con.extract_statements(sql)
            if len(statements) != 1:
                raise ReadOnlyViolation(f"queries are read-only, one per call: {len(statements)} statements")
            kind = statements[0].type.name
            if kind not in READ_STATEMENTS:
                allowed = " or ".join(READ_STATEMENTS)
                raise ReadOnlyViolation(f"queries are read-only: a {kind} statement; only {allowed} runs here "
                                        "(export with --csv, --json or --parquet)")
            try:
                rel = con.execute(sql, params or [])
            except duckdb.PermissionException as e:
                raise ReadOnlyViolation(f"queries are read-only, without file or network access: {e}") from e
            columns = [d[0] for d in rel.description] if rel.description else []
            return columns, rel.fetchall()

    def rows(self, sql: str, params: Sequence | None = None) -> list[dict]:
        columns, rows = self.query(sql, params)
        return [dict(zip(columns, r, strict=True)) for r in rows]

    # -- datasets ----------------------------------------------------------------------------------------------
    def ensure_dataset(self, name: str, format: str, root_uri: str, options: dict | None = None,
                       val_fraction: float = 0.1, cache_uri: str | None = None) -> dict:
        """Register a dataset once; a second ingest of the same name must agree on its format."""
        with self.writer() as con:
            row = con.execute("SELECT format, options, val_fraction FROM datasets WHERE name = ?", [name]).fetchone()
            if row is None:
                con.execute("INSERT INTO datasets (name, format, root_uri, options, val_fraction, cache_uri) "
                            "VALUES (?, ?, ?, ?, ?, ?)",
                            [name, format, root_uri, json.dumps(options or {}), val_fraction, cache_uri])
            elif row[0] != format:
                raise ValueError(f"dataset {name!r} holds {row[0]} episodes; cannot add {format} episodes to it")
        return self.dataset(name)

    def dataset(self, name: str) -> dict:
        rows = self.rows("SELECT * FROM datasets WHERE name = ?", [name])
        if not rows:
            raise KeyError(f"no dataset {name!r} in the catalog {self.path}")
        d = rows[0]
        d["options"] = json.loads(d["options"]) if d["options"] else {}
        return d

    def datasets(self) -> list[str]:
        return [r["name"] for r in self.rows("SELECT name FROM datasets ORDER BY name")]

    def set_cache_uri(self, dataset: str, uri: str) -> None:
        with self.writer() as con:
            con.execute("UPDATE datasets SET cache_uri = ? WHERE name = ?", [uri, dataset])

    def set_norm_stats(self, dataset: str, uri: str) -> None:
        with self.writer() as con:
            con.execute("UPDATE datasets SET norm_stats_uri = ?, indexed_at = current_timestamp WHERE name = ?",
                        [uri, dataset])

    # -- episodes ----------------------------------------------------------------------------------------------
    def record_ingested(self, ep: EpisodeRow, category: str | None = None) -> None:
        """Insert or refresh an episode as `ingested`, with its task, operator and subtasks. An episode is one
        source: a row with the same source URI under another id (an earlier failed read) is replaced. A re-read
        of an episode that was read before (it failed a later stage) keeps its curation: the prompt, operator and
        subtask labels it has now (edits may have changed them), whether it is dropped, and the cuts that still
        fit it."""
        with self.writer() as con:
            kept = self._curation(con, ep)
            self._delete_episode(con, ep.dataset, ep.episode_id, ep.source_uri)
            prompt, operator = (kept["prompt"], kept["operator_id"]) if kept else (ep.prompt, ep.operator_id)
            con.execute(
                "INSERT INTO episodes (dataset, episode_id, task, operator_id, prompt, collected_at, duration_s, "
                "num_steps, source_uri, source_format, status, dropped, drop_reason, ingested_as) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, 'ingested', ?, ?, ?)",
                [ep.dataset, ep.episode_id, ep.task, operator, prompt,
                 ep.collected_at.replace(tzinfo=None) if ep.collected_at else None, ep.duration_s, ep.num_steps,
                 ep.source_uri, ep.source_format, bool(kept and kept["dropped"]), kept and kept["drop_reason"],
                 ep.dataset])
            subtasks = kept["subtasks"] if kept else ep.subtasks
            if subtasks:
                con.executemany("INSERT INTO subtasks VALUES (?, ?, ?, ?, ?)",
                                [[ep.dataset, ep.episode_id, s, e, label] for s, e, label in subtasks])
            cuts = [c for c in (kept["cuts"] if kept else ()) if c[1] <= (ep.num_steps or 0)]
            if cuts:
                con.executemany("INSERT INTO episode_cuts VALUES (?, ?, ?, ?)",
                                [[ep.dataset, ep.episode_id, a, b] for a, b in cuts])
            if ep.task:
                add_task(con, ep.task, category, ep.prompt)
            if ep.operator_id:
                con.execute("INSERT INTO operators (operator_id) VALUES (?) ON CONFLICT DO NOTHING",
                            [ep.operator_id])

    @staticmethod
    def _curation(con, ep: EpisodeRow) -> dict | None:
        """What curating the episode put on its row, if it was read before (not a failure at ingest)."""
        row = con.execute("SELECT prompt, operator_id, dropped, drop_reason FROM episodes WHERE dataset = ? AND "
                          "episode_id = ? AND source_uri = ? AND (status <> 'failed' OR failed_stage <> 'ingest')",
                          [ep.dataset, ep.episode_id, ep.source_uri]).fetchone()
        if row is None:
            return None
        key = [ep.dataset, ep.episode_id]
        return dict(zip(("prompt", "operator_id", "dropped", "drop_reason"), row, strict=True)) | {
            "subtasks": con.execute("SELECT start_step, end_step, label FROM subtasks WHERE dataset = ? AND "
                                    "episode_id = ? ORDER BY start_step", key).fetchall(),
            "cuts": con.execute("SELECT start_step, end_step FROM episode_cuts WHERE dataset = ? AND episode_id = ? "
                                "ORDER BY start_step", key).fetchall()}

    def ingested_sources(self, dataset: str, uris: Sequence[str]) -> dict[str, tuple[str, str]]:
        """Source URI -> (dataset it is in now, status) of the episodes ingested into `dataset` from those
        sources: a split or merge may have moved them on, and they stay ingested all the same."""
        if not uris:
            return {}
        rows = self.rows("SELECT source_uri, dataset, status FROM episodes WHERE ingested_as = ? AND source_uri IN "
                         "(SELECT unnest(?::VARCHAR[]))", [dataset, list(uris)])
        return {r["source_uri"]: (r["dataset"], r["status"]) for r in rows}

    @staticmethod
    def _delete_episode(con, dataset: str, episode_id: str, source_uri: str) -> None:
        ids = [episode_id] + [r for (r,) in con.execute(
            "SELECT episode_id FROM episodes WHERE dataset = ? AND source_uri = ?", [dataset, source_uri]).fetchall()]
        for i in set(ids):
            for table in ("subtasks", "episode_cuts", "episode_quality", "episodes"):  # a new read starts afresh
                con.execute(f"DELETE FROM {table} WHERE dataset = ? AND episode_id = ?", [dataset, i])

    def record_failed(self, dataset: str, episode_id: str, source_uri: str, source_format: str, stage: str,
                      error: str, task: str | None = None) -> None:
        """Mark an episode failed with its reason, keeping what an earlier stage recorded about it."""
        with self.writer() as con:
            exists = con.execute("SELECT 1 FROM episodes WHERE dataset = ? AND episode_id = ?",
                                 [dataset, episode_id]).fetchone()
            if exists:
                con.execute("UPDATE episodes SET status = 'failed', failed_stage = ?, error = ?, "
                            "updated_at = current_timestamp WHERE dataset = ? AND episode_id = ?",
                            [stage, error, dataset, episode_id])
            else:
                self._delete_episode(con, dataset, episode_id, source_uri)
                con.execute("INSERT INTO episodes (dataset, episode_id, task, source_uri, source_format, status, "
                            "failed_stage, error) VALUES (?, ?, ?, ?, ?, 'failed', ?, ?)",
                            [dataset, episode_id, task, source_uri, source_format, stage, error])

    def record_encoded(self, dataset: str, episode_id: str, cache_uri: str, size_bytes: int, split: str) -> None:
        with self.writer() as con:
            con.execute("UPDATE episodes SET status = 'encoded', cache_uri = ?, bytes = ?, split = ?, error = NULL, "
                        "failed_stage = NULL, updated_at = current_timestamp WHERE dataset = ? AND episode_id = ?",
                        [cache_uri, size_bytes, split, dataset, episode_id])

    def record_indexed(self, dataset: str, episode_ids: Sequence[str]) -> None:
        with self.writer() as con:
            con.executemany("UPDATE episodes SET status = 'indexed', updated_at = current_timestamp "
                            "WHERE dataset = ? AND episode_id = ?", [[dataset, i] for i in episode_ids])

    def episodes(self, dataset: str | None = None, status: str | Sequence[str] | None = None) -> list[dict]:
        where, params = [], []
        if dataset is not None:
            where.append("dataset = ?")
            params.append(dataset)
        if status is not None:
            statuses = [status] if isinstance(status, str) else list(status)
            where.append(f"status IN ({', '.join('?' * len(statuses))})")
            params += statuses
        sql = "SELECT * FROM episodes" + (" WHERE " + " AND ".join(where) if where else "") + \
            " ORDER BY dataset, episode_id"
        return self.rows(sql, params)

    def episode_sources(self, dataset: str) -> dict[str, str]:
        """Episode id -> source URI of a dataset's indexed episodes."""
        rows = self.rows("SELECT episode_id, source_uri FROM episodes WHERE dataset = ? AND status = 'indexed'",
                         [dataset])
        return {r["episode_id"]: r["source_uri"] for r in rows}

    def status(self, datasets: Sequence[str] | None = None) -> dict[str, list[dict]]:
        """Episodes and hours by dataset and status, usable hours by dataset and task, and every failure with its
        stage and reason; of `datasets`, or of all."""
        where, params = _among("dataset", datasets)
        failed = f"{where} {'AND' if where else 'WHERE'} status = 'failed'"
        return {
            "by_status": self.rows(f"SELECT dataset, status, count(*) AS episodes, round(sum(duration_s) / 3600, 4) "
                                   f"AS hours FROM episodes {where} GROUP BY ALL ORDER BY ALL", params),
            "by_task": self.rows(f"SELECT dataset, task, category, count(*) AS episodes, round(sum(duration_s) / 3600,"
                                 f" 4) AS hours FROM usable_episodes {where} GROUP BY ALL ORDER BY ALL", params),
            "failures": self.rows(f"SELECT dataset, episode_id, failed_stage, error FROM episodes {failed} "
                                  f"ORDER BY ALL", params)}

    def view(self, name: str) -> list[dict]:
        """The rows of one of the catalog's named views (`VIEWS`)."""
        if name not in VIEWS:
            raise KeyError(f"no view {name!r}; the catalog's views: {', '.join(VIEWS)}")
        return self.rows(f"SELECT * FROM {name}")

    def select_episodes(self, where: str | None = None, *, datasets: Sequence[str] | None = None,
                        split: str | None = None) -> list[dict]:
        """Indexed episodes matching a SQL predicate over `usable_episodes` (columns of `episodes` plus
        `canonical_task`, `category` and `kept_steps`), e.g. "operator_id = 'op-0' AND collected_at >= '2026-01-01'",
        with their subtasks, in a stable order. An episode with cuts is a row per window its cuts leave (`start`,
        `stop`). The rows have the fields of `abc_core.data.dataset.EpisodeRef`."""
        conditions, params = ["status = 'indexed'"], []
        if where:
            conditions.append(f"({where})")
        if datasets:
            conditions.append(f"dataset IN ({', '.join('?' * len(datasets))})")
            params += list(datasets)
        if split:
            conditions.append("split = ?")
            params.append(split)
        rows = self.rows(f"""
            WITH selected AS (SELECT * FROM usable_episodes WHERE {' AND '.join(conditions)})
            SELECT e.cache_uri, e.dataset, e.episode_id, e.num_steps, coalesce(e.prompt, '') AS prompt, e.operator_id,
                   list((s.start_step, s.end_step, s.label) ORDER BY s.start_step)
                       FILTER (WHERE s.label IS NOT NULL) AS subtasks
            FROM selected e LEFT JOIN subtasks s ON s.dataset = e.dataset AND s.episode_id = e.episode_id
            GROUP BY ALL ORDER BY e.dataset, e.episode_id""", params)
        cuts: dict[tuple[str, str], list[tuple[int, int]]] = {}
        for c in self.rows("SELECT * FROM episode_cuts WHERE dataset IN (SELECT unnest(?::VARCHAR[]))",
                           [sorted({r["dataset"] for r in rows})]) if rows else ():
            cuts.setdefault((c["dataset"], c["episode_id"]), []).append((c["start_step"], c["end_step"]))
        windows = []
        for r in rows:
            r["subtasks"] = tuple(map(tuple, r["subtasks"] or ()))
            cut = cuts.get((r["dataset"], r["episode_id"]))
            windows += [r | {"start": a, "stop": b} for a, b in kept_windows(r["num_steps"], cut)] if cut else [r]
        return windows

    # -- quality --------------------------------------------------------------------------------------------------
    def quality_todo(self, dataset: str | None = None, recheck: bool = False) -> list[dict]:
        """Indexed episodes without a quality check (all of them with `recheck`), of `dataset` or all."""
        where = "" if recheck else "AND q.episode_id IS NULL"
        rows = self.rows(f"SELECT e.dataset, e.episode_id, e.cache_uri, e.source_uri, e.source_format FROM episodes e "
                         f"LEFT JOIN episode_quality q USING (dataset, episode_id) WHERE e.status = 'indexed' "
                         f"{where} {'AND e.dataset = ?' if dataset else ''} ORDER BY e.dataset, e.episode_id",
                         [dataset] if dataset else [])
        return rows

    def record_quality(self, dataset: str, episode_id: str, quality: dict) -> None:
        with self.writer() as con:
            con.execute("DELETE FROM episode_quality WHERE dataset = ? AND episode_id = ?", [dataset, episode_id])
            con.execute(f"INSERT INTO episode_quality (dataset, episode_id, {', '.join(quality)}) VALUES "
                        f"(?, ?, {', '.join('?' * len(quality))})", [dataset, episode_id, *quality.values()])

    # -- training -------------------------------------------------------------------------------------------------
    def record_run(self, run_id: str, kind: str, config: dict, run_dir: str, parent: str | None = None,
                   selection: dict | None = None) -> None:
        """Start (or restart, on resume) a training run."""
        with self.writer() as con:
            con.execute("""
                INSERT INTO runs (run_id, kind, parent, config, selection, run_dir, status)
                VALUES (?, ?, ?, ?, ?, ?, 'running')
                ON CONFLICT (run_id) DO UPDATE SET status = 'running', updated_at = now()""",
                        [run_id, kind, parent, json.dumps(config), json.dumps(selection), run_dir])

    def finish_run(self, run_id: str, status: str = "finished") -> None:
        with self.writer() as con:
            con.execute("UPDATE runs SET status = ?, updated_at = now() WHERE run_id = ?", [status, run_id])

    def record_metrics(self, run_id: str, step: int, metrics: dict[str, float]) -> None:
        with self.writer() as con:
            con.executemany("INSERT OR REPLACE INTO train_metrics VALUES (?, ?, ?, ?)",
                            [[run_id, step, k, float(v)] for k, v in metrics.items()])

    def record_checkpoint(self, checkpoint_id: str, run_id: str, step: int, preset: str, conditioning: str,
                          path: str, parent: str | None, mixture: dict | None, metrics: dict,
                          family: str = "dit") -> None:
        with self.writer() as con:
            con.execute("INSERT OR REPLACE INTO checkpoints (checkpoint_id, run_id, parent, step, preset, conditioning,"
                        " mixture, metrics, path, family) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                        [checkpoint_id, run_id, parent, step, preset, conditioning, json.dumps(mixture),
                         json.dumps(metrics), path, family])

    def prune_checkpoint(self, checkpoint_id: str) -> None:
        with self.writer() as con:
            con.execute("UPDATE checkpoints SET path = NULL WHERE checkpoint_id = ?", [checkpoint_id])

    def checkpoint(self, checkpoint_id: str) -> dict:
        rows = self.rows("SELECT * FROM checkpoints WHERE checkpoint_id = ?", [checkpoint_id])
        if not rows:
            raise KeyError(f"no checkpoint {checkpoint_id!r} in the catalog")
        return rows[0]

    def run(self, run_id: str) -> dict:
        """A training run's row: kind, parent, status, its folder, the config and selection it started with."""
        rows = self.rows("SELECT * FROM runs WHERE run_id = ?", [run_id])
        if not rows:
            raise KeyError(f"no run {run_id!r} in the catalog")
        return rows[0]

    def kept_checkpoints(self) -> dict[str, str]:
        """Checkpoint id -> folder of every checkpoint whose files are kept, oldest first."""
        rows = self.rows("SELECT checkpoint_id, path FROM checkpoints WHERE path IS NOT NULL ORDER BY created_at")
        return {r["checkpoint_id"]: r["path"] for r in rows}

    def run_checkpoints(self, run_id: str) -> list[dict]:
        """A run's checkpoints by step: whether each is kept, and its metrics (rounded)."""
        rows = self.rows("SELECT checkpoint_id, step, path IS NOT NULL AS kept, metrics FROM checkpoints "
                         "WHERE run_id = ? ORDER BY step", [run_id])
        return [{"checkpoint": r["checkpoint_id"], "step": r["step"], "kept": r["kept"],
                 **{k: round(v, 4) for k, v in json.loads(r["metrics"] or "{}").items()}} for r in rows]

    # -- evaluation -----------------------------------------------------------------------------------------------
    def record_trial(self, trial: dict, items: dict[str, int], max_points: dict[str, int]) -> None:
        """A finished trial (sim): the row and its rubric breakdown, replacing an earlier record of the same id."""
        with self.writer() as con:
            con.execute("DELETE FROM scores WHERE trial_id = ?", [trial["trial_id"]])
            con.execute("DELETE FROM trials WHERE trial_id = ?", [trial["trial_id"]])
            con.execute(f"INSERT INTO trials ({', '.join(trial)}, scored_at) VALUES "
                        f"({', '.join('?' * len(trial))}, now())", list(trial.values()))
            con.executemany("INSERT INTO scores VALUES (?, ?, ?, ?)",
                            [[trial["trial_id"], k, v, max_points[k]] for k, v in items.items()])

    def scored_sim_trials(self, checkpoint_ids: Sequence[str], task: str) -> dict[tuple[str, int], dict]:
        """(checkpoint id, seed) -> the runner settings it was scored under, for the scored sim trials of `task`."""
        if not checkpoint_ids:
            return {}
        rows = self.rows(f"SELECT checkpoint_id, seed, config FROM trials WHERE mode = 'sim' AND task = ? AND "
                         f"status = 'scored' AND checkpoint_id IN ({', '.join('?' * len(checkpoint_ids))})",
                         [task, *checkpoint_ids])
        return {(r["checkpoint_id"], r["seed"]): json.loads(r["config"] or "{}") for r in rows}

    def scores(self, checkpoint_ids: Sequence[str] | None = None) -> list[dict]:
        """Trials, strict success, progress, successes, mean reward (score) and mean max progress per checkpoint,
        task and mode (of `checkpoint_ids`, or all)."""
        where, params = _among("checkpoint_id", checkpoint_ids)
        return self.rows(f"SELECT checkpoint_id, task, mode, trials, round(strict_success, 3) AS strict_success, "
                         f"round(progress, 3) AS progress, successes, round(mean_reward, 3) AS mean_reward, "
                         f"round(max_progress, 3) AS max_progress FROM checkpoint_scores {where} ORDER BY ALL",
                         params)

    def checkpoint_table(self, task: str | None = None) -> list[dict]:
        """One row per (checkpoint, task): sim and real strict success, progress and trials, and the checkpoint's
        metrics (JSON) at its step."""
        where, params = ("WHERE s.task = ?", [task]) if task else ("", [])
        return self.rows(f"""
            SELECT s.checkpoint_id, s.task,
                   max(s.strict_success) FILTER (WHERE s.mode = 'sim') AS sim_success,
                   max(s.progress) FILTER (WHERE s.mode = 'sim') AS sim_progress,
                   max(s.trials) FILTER (WHERE s.mode = 'sim') AS sim_trials,
                   max(s.strict_success) FILTER (WHERE s.mode = 'real') AS real_success,
                   max(s.progress) FILTER (WHERE s.mode = 'real') AS real_progress,
                   max(s.trials) FILTER (WHERE s.mode = 'real') AS real_trials,
                   any_value(c.metrics) AS metrics
            FROM checkpoint_scores s LEFT JOIN checkpoints c USING (checkpoint_id) {where}
            GROUP BY ALL ORDER BY ALL""", params)

    def workspace_summary(self) -> dict:
        """Everything the workspace report shows, as rows."""
        return {
            "totals": self.rows(
                "SELECT count(*) AS episodes, coalesce(sum(duration_s), 0) / 3600 AS hours, count(DISTINCT task) AS "
                "tasks, count(DISTINCT operator_id) AS operators FROM usable_episodes")[0]
            | self.rows("SELECT count(*) AS failed FROM episodes WHERE status = 'failed'")[0],
            "by_task": self.rows("SELECT task, category, episodes, hours FROM hours_by_task"),
            "by_category": self.rows("SELECT category, tasks, episodes, hours FROM hours_by_category"),
            "by_operator": self.rows("SELECT operator_id, episodes, hours FROM hours_by_operator"),
            "runs": self.rows(
                "SELECT r.run_id, r.kind, r.parent, r.status, max(c.step) AS last_step, count(c.path) AS kept, "
                "r.started_at FROM runs r LEFT JOIN checkpoints c USING (run_id) GROUP BY ALL ORDER BY r.started_at"),
            "metrics": self.rows("SELECT run_id, step, name, value FROM train_metrics WHERE name IN "
                                 "('train_loss', 'val_loss', 'val_action_error') ORDER BY run_id, step"),
            "scores": self.rows("SELECT checkpoint_id, task, mode, trials, strict_success, progress, max_progress, "
                                "duration_s FROM checkpoint_scores ORDER BY checkpoint_id, task, mode"),
            "checkpoints": self.checkpoint_table(),
            "queue": self.rows("SELECT checkpoint_id, task, count(*) AS queued FROM trials WHERE mode = 'real' "
                               "AND status = 'queued' GROUP BY ALL ORDER BY ALL"),
            "rounds": self.rows("SELECT round_id, round, task, parent_checkpoint, new_checkpoint, episodes, "
                                "intervention_ratio, sim_before, sim_after FROM dagger_rounds ORDER BY created_at"),
            "videos": self.rows("SELECT trial_id, video, score, max_score FROM trials WHERE video IS NOT NULL "
                                "ORDER BY scored_at DESC NULLS LAST, trial_id LIMIT 12"),
        }

    def real_trials(self, status: str | None = None) -> list[dict]:
        where, params = ("AND status = ?", [status]) if status else ("", [])
        return self.rows(f"SELECT trial_id, status, score, max_score, operator, scored_at FROM trials "
                         f"WHERE mode = 'real' {where} ORDER BY queued_at, trial_id", params)

    def queue_real_trials(self, checkpoint_id: str, task: str, trials: int, items: dict[str, int],
                          time_limit_s: float, config: dict | None = None) -> list[str]:
        """Real-robot trials of a checkpoint on a task, queued until it has `trials` of them (queued or scored;
        so a rerun adds nothing), numbered after those already there. Returns the ids added."""
        self.checkpoint(checkpoint_id)  # refuses an unknown checkpoint
        with self.writer() as con:
            start, have = con.execute("SELECT coalesce(max(seed) + 1, 0), count(*) FILTER (WHERE status <> 'failed') "
                                      "FROM trials WHERE mode = 'real' AND checkpoint_id = ? AND task = ?",
                                      [checkpoint_id, task]).fetchone()
            ids = [f"real/{checkpoint_id}/{task}/{n}" for n in range(start, start + max(0, trials - have))]
            if not ids:
                return []
            con.executemany("INSERT INTO trials (trial_id, checkpoint_id, task, mode, seed, status, max_score, "
                            "time_limit_s, config) VALUES (?, ?, ?, 'real', ?, 'queued', ?, ?, ?)",
                            [[t, checkpoint_id, task, start + i, sum(items.values()), time_limit_s,
                              json.dumps({"items": items, **(config or {})})] for i, t in enumerate(ids)])
        return ids

    def next_real_trial(self) -> dict | None:
        rows = self.rows("SELECT * FROM trials WHERE mode = 'real' AND status = 'queued' "
                         "ORDER BY queued_at, checkpoint_id, task, seed LIMIT 1")
        return rows[0] if rows else None

    def attach_rollout(self, trial_id: str, folder: str) -> None:
        """The recorded rollout of a queued real trial (kept whatever its scoring later says)."""
        with self.writer() as con:
            found = con.execute("SELECT status FROM trials WHERE trial_id = ? AND mode = 'real'", [trial_id]).fetchone()
            if found is None:
                raise KeyError(f"unknown real trial {trial_id!r}")
            con.execute("UPDATE trials SET rollout = ? WHERE trial_id = ?", [folder, trial_id])

    def score_real_trial(self, trial_id: str, points: dict[str, int], operator: str | None = None,
                         duration_s: float | None = None) -> dict:
        """Record an operator's rubric entry; everything is checked before anything is written."""
        with self.writer() as con:
            found = con.execute("SELECT status, config, max_score FROM trials WHERE trial_id = ? AND mode = 'real'",
                                [trial_id]).fetchone()
            if found is None:
                raise ScoreRejected(f"unknown trial {trial_id!r} (see `abc real-eval list`)")
            status, config, _ = found
            if status != "queued":
                raise ScoreRejected(f"trial {trial_id} is already {status}; a trial is scored once")
            if duration_s is not None and not 0 <= duration_s < math.inf:
                raise ScoreRejected(f"trial {trial_id}: duration {duration_s} s: expected a finite number of "
                                    "seconds, at least 0")
            items = json.loads(config)["items"]
            unknown = sorted(set(points) - set(items))
            missing = sorted(set(items) - set(points))
            if unknown or missing:
                raise ScoreRejected(f"trial {trial_id}: unknown items {unknown}, missing items {missing}; "
                                    f"expected {list(items)}")
            for item, value in points.items():
                if not 0 <= int(value) <= items[item]:
                    raise ScoreRejected(f"trial {trial_id}: item {item!r} = {value} is outside 0..{items[item]}")
            score, total = sum(int(v) for v in points.values()), sum(items.values())
            con.execute("UPDATE trials SET status = 'scored', score = ?, progress = ?, strict_success = ?, "
                        "duration_s = ?, operator = ?, scored_at = now() WHERE trial_id = ?",
                        [score, score / total, score == total, duration_s, operator, trial_id])
            con.executemany("INSERT INTO scores VALUES (?, ?, ?, ?)",
                            [[trial_id, k, int(v), items[k]] for k, v in points.items()])
        return {"trial_id": trial_id, "score": score, "max_score": total, "strict_success": score == total}

    # -- DAgger ---------------------------------------------------------------------------------------------------
    def last_round_checkpoint(self, task: str) -> str | None:
        """The checkpoint the newest DAgger round on `task` made, if any."""
        rows = self.rows("SELECT new_checkpoint FROM dagger_rounds WHERE task = ? ORDER BY round DESC LIMIT 1",
                         [task])
        return rows[0]["new_checkpoint"] if rows else None

    def round_with_tag(self, tag: str) -> int | None:
        """The number of the round whose id ends in `tag` (its parameters' digest), if it was recorded."""
        rows = self.rows("SELECT round FROM dagger_rounds WHERE round_id LIKE ?", [f"%-{tag}"])
        return rows[0]["round"] if rows else None

    def next_round(self, task: str) -> int:
        return self.rows("SELECT coalesce(max(round), 0) + 1 AS n FROM dagger_rounds WHERE task = ?", [task])[0]["n"]

    def record_round(self, row: dict) -> None:
        with self.writer() as con:
            con.execute("DELETE FROM dagger_rounds WHERE round_id = ?", [row["round_id"]])
            con.execute(f"INSERT INTO dagger_rounds ({', '.join(row)}) VALUES ({', '.join('?' * len(row))})",
                        list(row.values()))
