"""`abc serve`: a real Prefect server on 127.0.0.1 serving every deployment in prefect.yaml; a deployment run
through its API completes; Ctrl-C stops everything."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import yaml

ROOT = Path(__file__).parent.parent


def api(url: str, path: str, body: dict | None = None, attempts: int = 6):
    """One call to the server's REST API. Like Prefect's own client, it retries 429, 502 and 503: the server
    answers 503 when its SQLite database is briefly locked, as it can be while `abc serve` registers deployments
    on a busy machine."""
    request = urllib.request.Request(f"{url}{path}", data=json.dumps(body).encode() if body is not None else None,
                                     headers={"Content-Type": "application/json"},
                                     method="POST" if body is not None else "GET")
    for attempt in range(attempts):
        try:
            with urllib.request.urlopen(request, timeout=10) as r:
                return json.loads(r.read())
        except urllib.error.HTTPError as e:
            if e.code not in (429, 502, 503) or attempt == attempts - 1:
                raise
            time.sleep(2**attempt)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_serve_runs_a_deployment_through_a_real_server_and_stops_on_ctrl_c(tmp_path):
    port = free_port()
    url = f"http://127.0.0.1:{port}/api"
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")} | {"ABC_HOME": str(tmp_path)}
    proc = subprocess.Popen([sys.executable, "-m", "abc_cli.main", "serve", "--port", str(port)], env=env, cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        expected = len(yaml.safe_load((ROOT / "prefect.yaml").read_text())["deployments"])
        deadline, found = time.monotonic() + 240, []
        while time.monotonic() < deadline and len(found) < expected:
            assert proc.poll() is None, proc.stdout.read()[-3000:]
            try:
                found = api(url, "/deployments/filter", {})
            except OSError:
                pass
            time.sleep(1)
        assert len(found) == expected
        flows = {f["id"]: f["name"] for f in api(url, "/flows/filter", {})}
        names = {f"{flows[d['flow_id']]}/{d['name']}" for d in found}
        assert {"pretrain/default", "sim-eval-sweep/default", "dagger-round/default"} <= names
        sweep = next(d for d in found if flows[d["flow_id"]] == "sim-eval-sweep")
        assert sweep["schedules"] and sweep["schedules"][0]["schedule"]["interval"] == 900

        index = next(d for d in found if flows[d["flow_id"]] == "index")
        run = api(url, f"/deployments/{index['id']}/create_flow_run", {"parameters": {}})
        state = None
        while time.monotonic() < deadline + 120:
            state = api(url, f"/flow_runs/{run['id']}")["state"]["type"]
            if state in ("COMPLETED", "FAILED", "CRASHED"):
                break
            time.sleep(1)
        assert state == "COMPLETED"
        assert (tmp_path / "catalog.duckdb").exists()  # the run used this workspace
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            output = proc.communicate(timeout=150)[0]
        except subprocess.TimeoutExpired:
            subprocess.run(["pkill", "-9", "-f", f"--port {port}"])  # the server and the serving process too
            raise
    assert proc.returncode == 0, output[-3000:]
    with socket.socket() as s:
        assert s.connect_ex(("127.0.0.1", port)) != 0  # the server is gone
