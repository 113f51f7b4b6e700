"""`abc serve`: a local Prefect server on 127.0.0.1 (its home inside $ABC_HOME) and one process serving every
deployment in prefect.yaml, so that `prefect deployment run pretrain/default -p steps=...` works from another
shell. Ctrl-C stops both. (On a cluster, use a process work pool instead: see prefect.yaml.)"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import urllib.request
from importlib import import_module
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def deployments() -> list:
    """prefect.yaml's deployments as runner deployments of their flows (parameters and schedules included)."""
    import yaml

    spec = yaml.safe_load((ROOT / "prefect.yaml").read_text())
    out = []
    for d in spec["deployments"]:
        file, func = d["entrypoint"].split(":")
        flow = getattr(import_module(file.removesuffix(".py").replace("/", ".")), func)
        interval = [s["interval"] for s in d.get("schedules", []) if "interval" in s] or None
        cron = [s["cron"] for s in d.get("schedules", []) if "cron" in s] or None
        out.append(flow.to_deployment(d["name"], parameters=d.get("parameters"), description=d.get("description"),
                                      interval=interval, cron=cron))
    return out


def wait_healthy(url: str, process: subprocess.Popen, timeout_s: float = 120) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"the Prefect server exited with {process.returncode}")
        try:
            with urllib.request.urlopen(f"{url}/health", timeout=2) as r:
                if r.status == 200:
                    return
        except OSError:
            time.sleep(0.5)
    raise TimeoutError(f"no Prefect server answered at {url} within {timeout_s:.0f} s")


def run(port: int, home: Path) -> int:
    """Start the server, then the deployment server; block until Ctrl-C or SIGTERM (or either exits); stop both."""
    for sig in (signal.SIGINT, signal.SIGTERM):  # also when started with SIGINT ignored (a background job)
        signal.signal(sig, _interrupt)
    url = f"http://127.0.0.1:{port}/api"
    env = {**os.environ, "PREFECT_HOME": str(home), "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
           "DO_NOT_TRACK": "1", "PREFECT_API_URL": url, "ABC_PROJECT_DIR": str(ROOT)}
    server = subprocess.Popen([sys.executable, "-m", "prefect", "server", "start", "--host", "127.0.0.1", "--port",
                               str(port)], env={k: v for k, v in env.items() if k != "PREFECT_API_URL"},
                              cwd=ROOT, start_new_session=True)
    served = None
    try:
        wait_healthy(url, server)
        print(f"Prefect server: {url.removesuffix('/api')} (UI and API); home {home}", flush=True)
        # the port in the command line only names the process (ps, pkill) after the server it serves to
        served = subprocess.Popen([sys.executable, "-m", "abc_cli.serve", "--port", str(port)], env=env, cwd=ROOT,
                                  start_new_session=True)
        while server.poll() is None and served.poll() is None:
            time.sleep(0.5)
        return served.returncode or server.returncode or 0
    except KeyboardInterrupt:
        print("stopping", flush=True)
        return 0
    finally:
        stop([p for p in (served, server) if p is not None])


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def stop(processes: list[subprocess.Popen], grace_s: float = 20.0) -> None:
    """SIGTERM to every process group at once, then SIGKILL what is still there after `grace_s`."""
    alive = [p for p in processes if p.poll() is None]
    for p in alive:
        os.killpg(p.pid, signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for p in alive:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()

if __name__ == "__main__":  # the deployment-serving process `run` starts
    from prefect import serve

    sys.path.insert(0, str(ROOT))
    serve(*deployments())
