"""Robot-side benchmark: `python -m bench.robot [--seconds 3] [--repeats 8] [--presets tiny S] [--no-compile]`.

Measured in one run, printed as two tables with the machine's load at start and end:
1. node tick jitter: a node of the station framework ticking at 30 Hz and at 240 Hz in its own process, with the
   final busy-spin (300 µs) and without it (sleep alone), on an idle machine and beside one busy process per
   core: each tick's period error (the time between two published messages, less the period) at p50, p99 and
   max, and the ticks dropped;
2. policy latency per chunk (one observation of three 224 px views, 10 Euler steps) for each preset: the policy
   called in this process with its vision features computed once and reused by every Euler step, and recomputed
   at every step; the same request through `ServedPolicy` (parsing, resize, normalization); and through the
   websocket to `abc serve-policy` in its own process (msgpack, the socket, the server). Eager and with
   torch.compile of the head's velocity (fullgraph, on the server). With each, the RTC prefix it implies at
   30 Hz: ⌈p95 latency × 30⌉ + 1 steps, what the deployment loop would send.
Every process runs 1 torch thread (the server and the client share this machine's cores).
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np
import torch
from rich.console import Console
from rich.table import Table

from abc_core import layout
from abc_core.robot import wire
from abc_core.robot.nodes import Node, NodeSpec, StationSpec, launch
from bench.eval import untrained_checkpoint
from bench.machine import machine_load

BUSY = "while True: pass"


class Ticker(Node):
    """Publishes nothing but its tick: the subscriber reads the period from the publisher's timestamps."""

    def tick(self) -> None:
        self.publish("tick", 0)


def jitter(rate_hz: float, spin: bool, busy: bool, seconds: float) -> dict:
    others = [subprocess.Popen([sys.executable, "-c", BUSY]) for _ in range(os.cpu_count() or 1)] if busy else []
    try:
        spec = StationSpec("bench", (NodeSpec("ticker", f"{__name__}:Ticker", rate_hz, ("tick",)),),
                           {"bench": ()})
        with launch(spec, spin_s=300e-6 if spin else 0.0) as station:
            me = station.client("bench", ("tick",))
            stamps: list[int] = []
            me.wait_for(("tick",), 30)
            t0 = time.monotonic()
            while time.monotonic() - t0 < seconds:
                if me.sub.poll(100):
                    topic, payload = me.sub.recv_multipart()
                    stamps.append(wire.unpackb(payload)["t_ns"])
    finally:
        for p in others:
            p.kill()
            p.wait()
    err = np.abs(np.diff(np.array(stamps)) / 1e9 - 1 / rate_hz) * 1e6
    dropped = int(sum(max(0, round(d * rate_hz / 1e9) - 1) for d in np.diff(np.array(stamps))))
    return {"ticks": len(stamps), "p50": np.percentile(err, 50), "p99": np.percentile(err, 99), "max": err.max(),
            "dropped": dropped}


def observation() -> dict:
    rng = np.random.default_rng(0)
    images = {r: rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for r in layout.CAMERA_ROLES}
    return {"images": images, "state": np.zeros(layout.DIM, np.float32), "prompt": "throw the plastic bottles away"}


def timed(call, repeats: int) -> list[float]:
    call()  # warm-up
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        call()
        out.append(time.perf_counter() - t0)
    return out


def serve(folder: Path, compile_: bool) -> tuple[subprocess.Popen, str]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cmd = [str(Path(sys.executable).parent / "abc"), "serve-policy", str(folder), "--port", str(port), "--threads",
           "1", *(["--compile"] if compile_ else [])]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + 300
    while True:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=1):
                return proc, f"ws://127.0.0.1:{port}"
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"abc serve-policy {folder} did not come up") from None
            time.sleep(0.3)


def latency_rows(name: str, folder: Path, repeats: int, compile_: bool) -> list[list]:
    from abc_core.robot.client import PolicyClient
    from abc_core.robot.policy_server import ServedPolicy
    from bench.train import chunk_seconds

    rows = []
    obs = observation()

    def row(path: str, mode: str, vision: str, seconds: list[float]):
        p50, p95 = np.percentile(seconds, 50) * 1000, np.percentile(seconds, 95) * 1000
        rows.append([name, path, mode, vision, f"{p50:.0f}", f"{p95:.0f}", str(math.ceil(p95 / 1000 * 30) + 1)])

    served = ServedPolicy(folder, compile=False)
    for cached in (True, False):
        row("policy call", "eager", "once per chunk" if cached else "every Euler step",
            chunk_seconds(served.policy, cached, repeats, size=224))
    row("ServedPolicy.infer", "eager", "once per chunk", timed(lambda: served.infer(obs), repeats))
    for mode in ("eager", "compiled") if compile_ else ("eager",):
        proc, url = serve(folder, mode == "compiled")
        try:
            client = PolicyClient(url, timeout=600)
            row("websocket round trip", mode, "once per chunk", timed(lambda c=client: c.infer(obs), repeats))
            client.close()
        finally:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(timeout=30)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="seconds per jitter measurement")
    parser.add_argument("--repeats", type=int, default=8, help="chunks per latency measurement")
    parser.add_argument("--presets", nargs="+", default=["tiny", "S"])
    parser.add_argument("--no-compile", action="store_true", help="skip the torch.compile rows")
    args = parser.parse_args()
    torch.set_num_threads(1)
    console = Console(width=200)
    load_start = machine_load()

    ticks = Table(title=f"node tick period error (µs), {args.seconds:.0f} s each")
    for column in ("rate", "busy-spin", "machine", "ticks", "p50", "p99", "max", "dropped"):
        ticks.add_column(column)
    for rate in (30.0, 240.0):
        for busy in (False, True):
            for spin in (True, False):
                r = jitter(rate, spin, busy, args.seconds)
                ticks.add_row(f"{rate:.0f} Hz", "300 µs" if spin else "none (sleep only)",
                              f"{os.cpu_count()} busy processes" if busy else "idle", str(r["ticks"]),
                              f"{r['p50']:.0f}", f"{r['p99']:.0f}", f"{r['max']:.0f}", str(r["dropped"]))
    console.print(ticks)

    latency = Table(title="policy latency per chunk (ms), 1 torch thread per process")
    for column in ("preset", "path", "mode", "vision features", "p50", "p95", "prefix at 30 Hz"):
        latency.add_column(column)
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.presets:
            folder = untrained_checkpoint(Path(tmp), name)
            for row in latency_rows(name, folder, args.repeats, not args.no_compile):
                latency.add_row(*row)
    console.print(latency)
    console.print(f"machine load (1/5/15 min) at start {load_start}, at end {machine_load()}")


if __name__ == "__main__":
    main()
