"""Ingest benchmark: `python -m bench.ingest [--episodes 120] [--seconds 2]`.

How fast do many small episodes go through the data stages? `--episodes` synthetic recorder episodes (three
160×120 cameras, `--seconds` long each) are written once; then, for each runner (threads with 1 and 2 workers,
2 processes, a Dask LocalCluster of 2 processes), a fresh workspace ingests them and re-encodes them through the
same flows `abc prepare-data --runner R --workers N` runs, and index and the quality checks follow (after one
untimed warm-up on two episodes: Prefect's temporary server, the imports). Printed per runner and stage: wall
time, episodes/s and hours of data/s, measured in one run side by side, with the machine's load at start and
end. A process pool or Dask pays its workers' start (and their imports) in every stage it runs.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from bench.machine import machine_load, use_workspace

CONFIGS = (("threads", 1), ("threads", 2), ("processes", 2), ("dask", 2))


def run(config: tuple[str, int], raw: Path, home: Path) -> dict[str, float]:
    from flows.index import index
    from flows.ingest import ingest
    from flows.quality import quality
    from flows.reencode import reencode
    from tasks.fanout import on_runner

    runner, workers = config
    os.environ["ABC_HOME"] = str(home)
    times = {}
    t0 = time.perf_counter()
    on_runner(ingest, runner, workers)(str(raw), "recorder", "bench")
    times["ingest"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    on_runner(reencode, runner, workers)("bench", 224, workers)
    times["re-encode"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    on_runner(index, runner, workers)("bench")
    times["index"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    on_runner(quality, runner, workers)("bench")
    times["quality"] = time.perf_counter() - t0
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=120)
    parser.add_argument("--seconds", type=float, default=2.0, help="length of each episode")
    args = parser.parse_args()
    load_start = machine_load()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        use_workspace(root / "prefect-home")  # Prefect's home; each runner gets a workspace of its own below
        from abc_core.formats import synthetic
        from catalog import Catalog

        synthetic.write_dataset(root / "raw", episodes=args.episodes, seconds=args.seconds)
        synthetic.write_dataset(root / "warm-up", episodes=2, seconds=args.seconds)
        run(CONFIGS[0], root / "warm-up", root / "warm-up-home")  # Prefect's server, imports, the station model
        results = {}
        for config in CONFIGS:
            home = root / f"{config[0]}-{config[1]}"
            results[config] = run(config, root / "raw", home)
            hours = Catalog(home / "catalog.duckdb").rows("SELECT sum(duration_s) / 3600 AS h, count(*) AS n "
                                                          "FROM usable_episodes")[0]
            results[config]["hours"], results[config]["episodes"] = hours["h"], hours["n"]
    table = Table(title=f"{args.episodes} synthetic episodes of {args.seconds:g} s through the data stages "
                        "(wall s; episodes/s; data hours/s)")
    table.add_column("runner")
    for stage in ("ingest", "re-encode", "index", "quality"):
        table.add_column(stage, justify="right")
    for (runner, workers), r in results.items():
        cells = [f"{r[s]:.1f} s; {r['episodes'] / r[s]:.1f}/s; {r['hours'] / r[s]:.4f} h/s"
                 for s in ("ingest", "re-encode", "index", "quality")]
        table.add_row(f"{runner} × {workers}", *cells)
    console = Console(width=160)
    console.print(table)
    console.print(f"usable at the end: {r['episodes']} episodes, {r['hours'] * 3600:.0f} s of data per runner; "
                  f"load at start {load_start}, at end {machine_load()} (1/5/15 min), {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
