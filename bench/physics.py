"""Expert success on MuJoCo releases side by side: `python -m bench.physics [--versions installed latest] [--seeds 10]`.

Each release other than the installed (locked) one goes into its own small venv under the temp folder, which sees
this venv's packages behind its own, so only MuJoCo differs; `bench.sim --success-only` then runs the scripted
experts' success table in each, one after the other, and the tables are printed as one. A physics release that
moves expert success moves what a sim score means, so read a policy's sim scores against the release they were
measured on.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import sysconfig
import tempfile
import venv
from pathlib import Path

import mujoco
from rich.console import Console
from rich.table import Table

from abc_core.sim.experts import STYLES
from bench.machine import machine_load

ROOT = Path(__file__).resolve().parents[1]


def python_with(version: str) -> tuple[Path, str]:
    """A Python whose mujoco is `version` ('latest': the newest on the index) and whose other packages are this
    venv's, and the version it has."""
    if version in ("installed", mujoco.__version__):
        return Path(sys.executable), mujoco.__version__
    home = Path(tempfile.gettempdir()) / f"abc-bench-mujoco-{version}"
    python = home / "bin" / "python"
    if not python.exists():
        venv.create(home, with_pip=True, clear=True)
        site = Path(subprocess.check_output([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                                            text=True).strip())
        # addsitedir, unlike a plain path line, also runs this venv's own .pth files (the editable project)
        (site / "abc-base.pth").write_text(f"import site; site.addsitedir({sysconfig.get_paths()['purelib']!r})\n")
        # the requirement without a version takes the newest; pip installs only what this venv lacks or pins apart
        wanted = "mujoco" if version == "latest" else f"mujoco=={version}"
        subprocess.run([python, "-m", "pip", "install", "-q", wanted], check=True)
    found = subprocess.check_output([python, "-c", "import mujoco; print(mujoco.__version__)"], text=True).strip()
    return python, found


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--versions", nargs="+", default=["installed", "latest"],
                        help="MuJoCo releases: 'installed' (the lock's), 'latest', or version numbers")
    parser.add_argument("--seeds", type=int, default=10, help="seeds per task and style")
    args = parser.parse_args()
    console = Console()
    load_start = machine_load()
    pythons = {}
    for version in args.versions:
        python, found = python_with(version)
        pythons.setdefault(found, python)  # 'latest' may be the installed one
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for found, python in pythons.items():
            out = Path(tmp) / f"{found}.json"
            subprocess.run([python, "-m", "bench.sim", "--success-only", "--seeds", str(args.seeds), "--json", out],
                           check=True, cwd=ROOT)
            results[found] = json.loads(out.read_text())["rows"]
    table = Table(title=f"scripted experts: strict success (mean progress) over seeds 0..{args.seeds - 1}, "
                        "by MuJoCo release")
    table.add_column("task")
    table.add_column("style")
    for found in results:
        table.add_column(f"MuJoCo {found}" + (" (installed)" if found == mujoco.__version__ else ""))
    first = next(iter(results.values()))
    for row in first:
        cells = []
        for rows in results.values():
            match = next(r for r in rows if r["task"] == row["task"] and r["style"] == row["style"])
            cells.append(f"{match['success']:.0%} ({match['progress']:.0%})")
        table.add_row(row["task"], row["style"], *cells)
    for found, rows in results.items():
        success = sum(r["success"] for r in rows) / len(rows)
        console.print(f"MuJoCo {found}: all tasks and styles {success:.0%} strict success")
    console.print(table)
    console.print(f"styles: {', '.join(STYLES)}; machine load (1/5/15 min) at start {load_start}, "
                  f"at end {machine_load()}")


if __name__ == "__main__":
    main()
