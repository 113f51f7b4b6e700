"""Catalog benchmark: `python -m bench.catalog [--home DIR] [--repeats 10]`.

Does the catalog hold ABC-130K? A synthetic catalog of the corpus' size is built: 134,806 episodes over 195
tasks in the paper's seven categories with the appendix's task counts and hours, each task spelled in two to
four grammatical variants ("sort the legos into the containers", "Sorting legos into containers."), 300k
subtasks, 420 operators, and 2,000 failed episodes beside them. The task names go in through the catalog's own
ingest path (`add_task`: the normaliser merges the variants as they arrive); the episode rows are bulk-loaded.
Then the views are queried the way `abc sql` queries them (a read-only connection per query), and printed: the
category table beside the paper's, and each query's latency, with the file's size and the machine's load.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import duckdb
import numpy as np
import pyarrow as pa
from rich.console import Console
from rich.table import Table

from bench.machine import machine_load

EPISODES, SUBTASKS, OPERATORS = 134_806, 300_000, 420
FAILED = 2_000  # beside them, failed episodes (not counted in the views)
#: the paper's appendix: category -> (tasks, hours)
PAPER = {"pick-and-place": (67, 793), "fine-pick-and-place": (39, 736), "folding": (36, 883),
         "insertion-ejection": (19, 441), "tool-use": (16, 321), "sorting": (8, 205), "tying-untying": (10, 175)}
VERBS = {  # imperative -> gerund, per category
    "pick-and-place": {"put": "putting", "place": "placing", "move": "moving", "pack": "packing", "stack": "stacking"},
    "fine-pick-and-place": {"place": "placing", "arrange": "arranging", "set": "setting", "line": "lining"},
    "folding": {"fold": "folding", "roll": "rolling", "flatten": "flattening"},
    "insertion-ejection": {"insert": "inserting", "plug": "plugging", "eject": "ejecting", "slot": "slotting"},
    "tool-use": {"sweep": "sweeping", "scoop": "scooping", "wipe": "wiping", "pour": "pouring"},
    "sorting": {"sort": "sorting", "separate": "separating"},
    "tying-untying": {"tie": "tying", "untie": "untying", "knot": "knotting"},
}
OBJECTS = [("cup", "cups"), ("lego", "legos"), ("towel", "towels"), ("box", "boxes"), ("marker", "markers"),
           ("shirt", "shirts"), ("cable", "cables"), ("bottle", "bottles"), ("plate", "plates"), ("sock", "socks"),
           ("bag", "bags"), ("card", "cards"), ("block", "blocks"), ("ribbon", "ribbons"), ("bead", "beads"),
           ("battery", "batteries"), ("napkin", "napkins"), ("spoon", "spoons")]
PLACES = [("container", "containers"), ("bin", "bins"), ("tray", "trays"), ("drawer", "drawers"),
          ("rack", "racks"), ("basket", "baskets"), ("bowl", "bowls"), ("shelf", "shelves")]


def task_names(rng: np.random.Generator) -> dict[str, tuple[str, list[str]]]:
    """Canonical task -> (category, its variants): grammatical variants only (articles, gerund, case,
    punctuation), so every variant has its task's normal form and no two tasks share one."""
    from catalog.task_names import task_key

    out, keys = {}, set()
    for category, (n, _) in PAPER.items():
        verbs = list(VERBS[category].items())
        while sum(c == category for c, _ in out.values()) < n:
            verb, gerund = verbs[rng.integers(len(verbs))]
            obj, objs = OBJECTS[rng.integers(len(OBJECTS))]
            place, places = PLACES[rng.integers(len(PLACES))]
            name = f"{verb} the {objs} into the {places}"
            if task_key(name) in keys:
                continue
            keys.add(task_key(name))
            forms = [f"{gerund} {objs} into {places}", f"{verb.capitalize()} the {objs} into the {places}.",
                     f"{verb} {objs} into the {places}"]
            out[name] = (category, forms[: rng.integers(1, 4)])
    return out


def build(path: Path, seed: int = 0) -> dict:
    from catalog import Catalog
    from catalog.taxonomy import add_task

    rng = np.random.default_rng(seed)
    tasks = task_names(rng)
    catalog = Catalog(path)
    t0 = time.perf_counter()
    with catalog.writer() as con:
        for name, (category, _) in tasks.items():
            add_task(con, name, category, name)
        for variant in (v for _, variants in tasks.values() for v in variants):
            add_task(con, variant, None, variant)
    names_s = time.perf_counter() - t0
    # episodes per task in proportion to its category's hours; durations lognormal, scaled to the hours
    names = list(tasks)
    category = np.array([tasks[n][0] for n in names])
    hours = np.array([PAPER[c][1] / PAPER[c][0] for c in category]) * rng.lognormal(0, 0.5, len(names))
    for c, (_, h) in PAPER.items():
        hours[category == c] *= h / hours[category == c].sum()
    per_task = np.maximum(1, np.round(hours / hours.sum() * EPISODES)).astype(int)
    per_task[np.argmax(per_task)] += EPISODES - per_task.sum()
    task_of = np.repeat(np.arange(len(names)), per_task)
    seconds = rng.lognormal(0, 0.4, EPISODES)
    for i in range(len(names)):
        sel = task_of == i
        seconds[sel] *= hours[i] * 3600 / seconds[sel].sum()
    spelled = [rng.choice([names[i], *tasks[names[i]][1]]) for i in task_of]
    ids = [f"ep{i:06d}" for i in range(EPISODES)]
    operators = [f"op-{k:03d}" for k in rng.integers(0, OPERATORS, EPISODES)]
    steps = np.round(seconds * 30).astype(np.int32)
    episodes = pa.table({
        "dataset": ["abc-130k"] * EPISODES, "episode_id": ids, "task": spelled, "operator_id": operators,
        "prompt": spelled, "collected_at": pa.array(np.datetime64("2025-06-01") + rng.integers(0, 200 * 86400, EPISODES)
                                                    .astype("timedelta64[s]")),
        "duration_s": seconds, "num_steps": steps, "source_uri": [f"s3://abc-130k/{i}.mcap" for i in ids],
        "source_format": ["abc-mcap"] * EPISODES, "split": np.where(rng.random(EPISODES) < 0.1, "val", "train"),
        "cache_uri": [f"cache/abc-130k/episode_{i}" for i in ids], "bytes": steps.astype(np.int64) * 2600,
        "status": ["indexed"] * EPISODES})
    failed = pa.table({  # what a live corpus also holds: episodes that failed a stage, with the reason
        "dataset": ["abc-130k"] * FAILED, "episode_id": [f"failed{i:05d}" for i in range(FAILED)],
        "task": rng.choice(spelled, FAILED), "source_uri": [f"s3://abc-130k/failed{i:05d}.mcap" for i in range(FAILED)],
        "source_format": ["abc-mcap"] * FAILED, "status": ["failed"] * FAILED, "failed_stage": ["reencode"] * FAILED,
        "error": ["frame 812: invalid NAL unit"] * FAILED})
    owner = rng.integers(0, EPISODES, SUBTASKS)
    owner.sort()
    start = (rng.random(SUBTASKS) * steps[owner] * 0.7).astype(np.int32)
    subtasks = pa.table({"dataset": ["abc-130k"] * SUBTASKS, "episode_id": [ids[i] for i in owner],
                         "start_step": start, "end_step": np.minimum(steps[owner], start + 90 + start // 4),
                         "label": rng.choice(["reach", "grasp", "lift", "place", "fold", "release"], SUBTASKS)})
    t0 = time.perf_counter()
    with catalog.writer() as con:
        con.execute("INSERT INTO datasets (name, format, root_uri) VALUES ('abc-130k', 'abc-mcap', 's3://abc-130k')")
        con.register("new_episodes", episodes)
        con.execute(f"INSERT INTO episodes ({', '.join(episodes.column_names)}) SELECT * FROM new_episodes")
        con.register("failed_episodes", failed)
        con.execute(f"INSERT INTO episodes ({', '.join(failed.column_names)}) SELECT * FROM failed_episodes")
        con.register("new_subtasks", subtasks)
        con.execute("INSERT INTO subtasks SELECT * FROM new_subtasks")
        con.execute("INSERT INTO operators (operator_id) SELECT DISTINCT operator_id FROM new_episodes")
    return {"catalog": catalog, "names_s": names_s, "rows_s": time.perf_counter() - t0,
            "variants": sum(len(v) for _, v in tasks.values())}


QUERIES = {
    "categories (hours_by_category)": "SELECT category, title, tasks, episodes, hours FROM hours_by_category",
    "tasks (hours_by_task)": "SELECT * FROM hours_by_task",
    "task names (task_variants)": "SELECT * FROM task_variants",
    "operators (hours_by_operator)": "SELECT * FROM hours_by_operator",
    "annotated_hours": "SELECT * FROM annotated_hours",
    "a training selection": "SELECT count(*), sum(num_steps) FROM usable_episodes WHERE category = 'folding' "
                            "AND operator_id < 'op-100' AND split = 'train'",
    "episodes JOIN subtasks GROUP BY label":
        "SELECT s.label, count(*) AS subtasks, count(DISTINCT e.episode_id) AS episodes, "
        "sum(s.end_step - s.start_step) / 30 / 3600 AS hours FROM episodes e JOIN subtasks s "
        "USING (dataset, episode_id) WHERE e.status <> 'failed' GROUP BY s.label ORDER BY hours DESC",
    "open + close alone": "SELECT 1",
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--home", type=Path, default=None, help="keep the catalog here (default: temporary)")
    parser.add_argument("--repeats", type=int, default=10)
    args = parser.parse_args()
    console = Console(width=160)
    load_start = machine_load()
    with tempfile.TemporaryDirectory() as tmp:
        path = (args.home or Path(tmp)) / "catalog.duckdb"
        if path.exists():
            path.unlink()
        built = build(path)
        catalog = built["catalog"]
        latency = {}
        for label, sql in QUERIES.items():
            catalog.query(sql)  # warm-up
            times = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                columns, rows = catalog.query(sql)
                times.append(time.perf_counter() - t0)
            latency[label] = (float(np.median(times)), len(rows))
        table = Table(title="ABC-130K's categories: the paper's appendix and the synthetic catalog's views")
        for c in ("category", "tasks (paper)", "tasks (catalog)", "hours (paper)", "hours (catalog)", "episodes"):
            table.add_column(c, justify="left" if c == "category" else "right")
        rows = {r["category"]: r for r in catalog.rows(QUERIES["categories (hours_by_category)"])}
        for category, (tasks, hours) in PAPER.items():
            r = rows[category]
            table.add_row(r["title"], str(tasks), str(r["tasks"]), str(hours), f"{r['hours']:.0f}", str(r["episodes"]))
        totals = catalog.rows("SELECT count(*) AS episodes, count(DISTINCT task) AS names, count(DISTINCT "
                              "canonical_task) AS tasks, sum(duration_s) / 3600 AS hours, count(DISTINCT "
                              "operator_id) AS operators FROM usable_episodes")[0]
        table.add_row("all", "195", str(totals["tasks"]), "3554", f"{totals['hours']:.0f}", str(totals["episodes"]))
        console.print(table)
        queries = Table(title=f"query latency: a read-only connection per query, as `abc sql` opens (median of "
                              f"{args.repeats} after a warm-up; DuckDB {duckdb.__version__})")
        for c in ("query", "rows", "ms"):
            queries.add_column(c, justify="left" if c == "query" else "right")
        for label, (seconds, n) in latency.items():
            queries.add_row(label, str(n), f"{seconds * 1000:.0f}")
        console.print(queries)
        subtasks = catalog.rows("SELECT count(*) AS n FROM subtasks")[0]["n"]
        console.print(f"{totals['episodes']} episodes, {totals['names']} task names ({built['variants']} variants "
                      f"of {totals['tasks']} tasks), {subtasks} subtasks, {totals['operators']} operators; "
                      f"task names through the normaliser in {built['names_s']:.1f} s, rows bulk-loaded in "
                      f"{built['rows_s']:.1f} s; catalog file {path.stat().st_size / 2**20:.0f} MiB")
        console.print(f"load at start {load_start}, at end {machine_load()} (1/5/15 min)")


if __name__ == "__main__":
    main()
