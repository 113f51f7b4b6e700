"""Fault-injection benchmark: `python -m bench.faults [--kills 3] [--episodes 6] [--seed 0]`.

Does every stage survive being killed? Each stage of the pipeline runs as the `abc` command a user types (ingest,
reencode, index, train, sim-eval), on a small recorder dataset. First every stage runs once undisturbed in a
calibration workspace, which gives its duration. Then, in a fresh workspace, each stage is started and killed
(SIGKILL, the command and its processes) at a random point of that duration, `--kills` times in a row, and rerun
to completion. Printed per stage: kills survived (the rerun finished), duplicates found (catalog rows that should
be unique: an episode per source, a checkpoint per step, a trial per seed), episodes lost (compared with the
undisturbed run), orphaned temporary folders (`.tmp-*`, `.old-*` left in the workspace) and orphaned processes (a
Prefect server or worker that outlived its command). All but the first should be 0.
"""

from __future__ import annotations

import argparse
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from abc_core.formats import synthetic
from bench.machine import machine_load

TASK = "bottles:bottles=1"
#: what a rerun must not record twice (beyond the tables' primary keys): an episode per source file, a checkpoint
#: per run step, a trial per checkpoint, task, mode and seed
UNIQUE = {
    "episodes": "dataset, source_uri",
    "checkpoints": "run_id, step",
    "trials": "checkpoint_id, task, mode, seed",
}


def stages(raw: Path) -> list[tuple[str, list[str]]]:
    """(name, abc arguments) of each stage, in pipeline order."""
    return [
        ("ingest", ["ingest", str(raw), "--format", "recorder", "--dataset", "raw", "--val-fraction", "0.2"]),
        ("reencode", ["reencode", "--dataset", "raw", "--workers", "2"]),
        ("index", ["index", "--dataset", "raw"]),
        ("train", ["train", "-d", "raw", "--steps", "60", "--batch-size", "8", "--checkpoint-every", "20",
                   "--eval-every", "20", "--run-name", "faults", "--threads", "1"]),
        ("sim-eval", ["sim-eval", "-c", "faults/step_0000060", "--task", TASK, "--trials", "4",
                      "--max-seconds", "4", "--videos", "1", "--workers", "1"]),
    ]


def environment(home: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_API")}
    return env | {"ABC_HOME": str(home), "PREFECT_HOME": str(home / "prefect"), "DO_NOT_TRACK": "1",
                  "PREFECT_SERVER_ANALYTICS_ENABLED": "false"}


def abc(args: list[str], home: Path, log: Path, kill_after: float | None = None) -> tuple[int | None, float]:
    """Run `abc ARGS` in its own session; with `kill_after`, SIGKILL its whole session then. Returns (exit code,
    or None when killed; seconds)."""
    command = [str(Path(sys.executable).parent / "abc"), *args]
    start = time.monotonic()
    with log.open("a") as out:
        process = subprocess.Popen(command, env=environment(home), stdout=out, stderr=subprocess.STDOUT,
                                   start_new_session=True)
        try:
            code = process.wait(timeout=kill_after)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
            code = None
    return code, time.monotonic() - start


def session_processes(home: Path) -> list[int]:
    """Processes still running with this workspace in their environment (what a killed command left)."""
    found, marker = [], f"ABC_HOME={home}".encode()
    for environ in Path("/proc").glob("[0-9]*/environ"):
        try:
            if marker in environ.read_bytes().split(b"\0"):
                found.append(int(environ.parent.name))
        except OSError:
            continue
    return found


def duplicates(catalog) -> int:
    total = 0
    for table, key in UNIQUE.items():
        total += catalog.rows(f"SELECT coalesce(sum(n - 1), 0) AS d FROM (SELECT count(*) AS n FROM {table} "
                              f"GROUP BY {key})")[0]["d"]
    return int(total)


def temporaries(home: Path) -> list[Path]:
    return [p for pattern in (".tmp-*", ".old-*") for p in home.rglob(pattern) if "prefect" not in p.parts]


def usable(catalog) -> set[str]:
    return {r["episode_id"] for r in catalog.rows("SELECT episode_id FROM episodes WHERE status = 'indexed'")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kills", type=int, default=3, help="kills per stage before it is run to completion")
    parser.add_argument("--episodes", type=int, default=6, help="recorder episodes in the dataset")
    parser.add_argument("--seed", type=int, default=0, help="seed of the kill times")
    args = parser.parse_args()
    console = Console(width=200)
    load_start = machine_load()
    rng = random.Random(args.seed)
    from catalog import Catalog

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        raw = tmp / "raw"
        synthetic.write_dataset(raw, episodes=args.episodes, seconds=2.0, size=(96, 72), seed=1)
        calibration, home = tmp / "calibration", tmp / "faults"
        durations = {}
        for name, stage_args in stages(raw):
            code, seconds = abc(stage_args, calibration, tmp / "calibration.log")
            if code != 0:
                raise SystemExit(f"{name} failed undisturbed (exit {code}); see {tmp / 'calibration.log'}:\n"
                                 + (tmp / "calibration.log").read_text()[-3000:])
            durations[name] = seconds
        expected = usable(Catalog(calibration / "catalog.duckdb"))

        table = Table(title=f"{args.kills} SIGKILLs per stage at random points of its undisturbed duration, then a "
                            f"rerun to completion ({args.episodes} recorder episodes)")
        for column in ("stage", "undisturbed (s)", "killed at (s)", "kills survived", "duplicates found",
                       "episodes lost", "orphaned temp folders", "orphaned processes"):
            table.add_column(column)
        for name, stage_args in stages(raw):
            log = tmp / f"{name}.log"
            kills, orphans = [], 0
            for _ in range(args.kills):
                at = rng.uniform(0.1, 0.9) * durations[name]
                code, _ = abc(stage_args, home, log, kill_after=at)
                kills.append(f"{at:.1f}" if code is None else f"{at:.1f} (done first)")
                time.sleep(2)  # a parent-death signal is delivered at once; give what it ends time to exit
                orphans += len(session_processes(home))
                for pid in session_processes(home):  # so that the next attempt starts clean either way
                    os.kill(pid, signal.SIGKILL)
            code, _ = abc(stage_args, home, log)
            catalog = Catalog(home / "catalog.duckdb")
            lost = len(expected - usable(catalog)) if name in ("index", "train", "sim-eval") else "-"
            table.add_row(name, f"{durations[name]:.0f}", ", ".join(kills),
                          f"{args.kills}/{args.kills}" if code == 0 else f"rerun failed (exit {code}; {log})",
                          str(duplicates(catalog)), str(lost), str(len(temporaries(home))), str(orphans))
        console.print(table)
        console.print(f"machine load (1/5/15 min) at start {load_start}, at end {machine_load()}")
        shutil.rmtree(tmp / "calibration", ignore_errors=True)


if __name__ == "__main__":
    main()
