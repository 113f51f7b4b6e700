"""The robot side end to end on the simulated station, over real sockets: `abc serve-policy` in its own process,
`abc robot run` deploying through it at 30 Hz, the episode recorded in the recorder format and ingested into the
catalog; a server killed mid-episode leaves the arms holding, then home."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from conftest import tiny_checkpoint

from abc_core import layout
from abc_core.formats import recorder
from abc_core.robot.deploy import DeployConfig
from abc_core.robot.run import remote_policy, run_sim_station
from abc_core.robot.safety import SafetyLimits
from abc_core.sim.station import HOME

ABC = str(Path(sys.executable).parent / "abc")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def checkpoint(tmp_path):
    """Actions spread a little around the home pose: the arms move, and stay in reach."""
    return tiny_checkpoint(tmp_path / "ckpt", HOME, np.full(layout.DIM, 0.05))


@pytest.fixture
def policy_server(checkpoint, workspace):
    port = free_port()
    proc = subprocess.Popen([ABC, "serve-policy", str(checkpoint), "--port", str(port), "--threads", "1"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.monotonic() + 120
    while True:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=1):
                break
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                proc.kill()
                raise RuntimeError(f"abc serve-policy did not come up:\n{proc.stdout.read().decode()}") from None
            time.sleep(0.2)
    yield proc, f"ws://127.0.0.1:{port}"
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=10)


def test_a_sim_station_deploys_a_checkpoint_served_by_abc_serve_policy(policy_server, workspace):
    from catalog import Catalog

    proc, url = policy_server
    run = subprocess.run([ABC, "robot", "run", "--policy", url, "--seconds", "2", "--image-size", "64", "--seed",
                          "20000", "--dataset", "robot-sim", "--deadline", "10"], capture_output=True, text=True,
                         timeout=600)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "ingested into dataset robot-sim" in run.stdout
    folders = list((workspace.data_dir / "robot" / "bottles").glob("episode_*"))
    assert len(folders) == 1
    episode = recorder.read(recorder.source_uri(folders[0]))
    assert episode.num_steps == 60 and episode.actions.shape == (60, layout.DIM)
    times = np.load(folders[0] / "step_times.npy")
    assert len(times) == 60 and np.median(np.diff(times)) == pytest.approx(1 / 30, abs=0.004)  # paced at 30 Hz
    deployed = json.loads((folders[0] / "episode.json").read_text())["extra"]["deployment"]
    assert deployed["station"] == "sim" and deployed["policy"] == url and deployed["stop_reason"] == "time limit"
    assert deployed["chunks"] >= 2
    assert np.abs(np.diff(episode.actions, axis=0)).max() > 1e-3  # the policy moved the arms
    rows = Catalog(workspace.catalog_path).rows("SELECT status, num_steps FROM episodes WHERE dataset = 'robot-sim'")
    assert rows == [{"status": "indexed", "num_steps": 60}]


def test_a_killed_server_makes_the_arms_hold_then_go_home(policy_server, tmp_path):
    proc, url = policy_server
    infer, meta = remote_policy(url, "throw the plastic bottles into the bin", timeout=2.0)
    calls = {"n": 0}

    def then_killed(observation, prefix):
        calls["n"] += 1
        if calls["n"] == 4:
            os.killpg(proc.pid, signal.SIGKILL)  # the server dies mid-episode
            proc.wait(timeout=10)
        return infer(observation, prefix)

    config = DeployConfig(horizon=8, hold_s=0.5, home_s=5.0, deadline_s=10.0)  # lost by the kill, not by slowness
    (episode,) = run_sim_station("bottles:bottles=1", [20001], then_killed, tmp_path / "out", "killed",
                                 image_size=64, max_seconds=20, config=config)
    result = episode.result
    assert result.stop_reason.startswith("policy lost: lost the policy server"), result.stop_reason
    phases = [s.phase for s in result.steps]
    first_hold = phases.index("hold")
    assert phases[first_hold: first_hold + 15] == ["hold"] * 15 and phases[-1] == "home"
    commands = np.stack([s.command for s in result.steps])
    limits = SafetyLimits.yam()
    assert (np.abs(np.diff(commands, axis=0)) <= limits.per_step() + 1e-9).all()  # never a jump
    arms = [i for i in range(layout.DIM) if i not in layout.GRIPPER_INDICES]
    np.testing.assert_allclose(commands[-1][arms], HOME[arms], atol=1e-3)
    assert (episode.folder / "episode.json").is_file()  # the stop is recorded too
    assert len(np.load(episode.folder / "actions.npy")) == len(result.steps)


def test_real_eval_run_deploys_the_next_trial_keeps_its_rollout_and_takes_its_score(checkpoint, workspace):
    from typer.testing import CliRunner

    from abc_cli.main import app
    from catalog import Catalog

    catalog = Catalog(workspace.catalog_path)
    catalog.record_checkpoint("run/step_1", "run", 1, "tiny", "adaln", str(checkpoint), None, None, {})
    cli = CliRunner()
    assert cli.invoke(app, ["real-eval", "queue", "-c", "run/step_1", "-t", "bottles:bottles=1", "--trials", "2"]
                      ).exit_code == 0
    trial = "real/run/step_1/bottles:bottles=1/0"
    with catalog.writer() as con:  # short trials
        con.execute("UPDATE trials SET time_limit_s = 3 WHERE mode = 'real'")
    # the operator's first entry is out of range: refused, and asked again
    ran = cli.invoke(app, ["real-eval", "run", "--image-size", "64", "--operator", "ana"], input="2\n0\n")
    assert ran.exit_code == 0, ran.output
    assert "bottle0 in bin (0..1)" in ran.output and "time limit 3 s" in ran.output
    assert "refused: " in ran.output and "outside 0..1" in ran.output
    row = catalog.rows("SELECT status, score, operator, rollout, duration_s FROM trials WHERE trial_id = ?",
                       [trial])[0]
    assert row["status"] == "scored" and row["score"] == 0 and row["operator"] == "ana"
    rollout = Path(row["rollout"])
    assert (rollout / "episode.json").is_file() and len(np.load(rollout / "actions.npy")) == 90
    assert json.loads((rollout / "episode.json").read_text())["extra"]["deployment"]["trial_id"] == trial
    assert row["duration_s"] == 3.0  # ran to the time limit
    # the next run takes the next trial
    second = cli.invoke(app, ["real-eval", "run", "--image-size", "64", "--item", "bottle0 in bin=0"])
    assert second.exit_code == 0, second.output
    assert catalog.rows("SELECT count(*) AS n FROM trials WHERE status = 'queued'")[0]["n"] == 0


def test_a_station_from_yaml_with_a_keyboard_pedal_whose_e_stop_holds_the_arms(checkpoint, tmp_path):
    """The sim arms and cameras with the keyboard pedal on a pseudo-terminal, launched from YAML: pressing 'e'
    mid-episode stops it, and the arms hold."""
    import pty

    from abc_core.robot.nodes import StationSpec
    from abc_core.robot.run import local_policy, run_station

    master, slave = pty.openpty()
    scene = '{task: "bottles:bottles=1", seed: 20002, image_size: 64}'
    cameras = "\n".join(
        f"  - {{name: camera-{r}, kind: sim-camera, rate_hz: 30, publishes: [camera/{r}], subscribes: [sim/qpos],"
        f" options: {{task: 'bottles:bottles=1', seed: 20002, image_size: 64, role: {r}}}}}"
        for r in layout.CAMERA_ROLES)
    config = tmp_path / "station.yaml"
    config.write_text(f"""name: desk
nodes:
  - {{name: arms, kind: sim-arms, rate_hz: 30, publishes: [arms/state, sim/qpos, sim/rubric],
     subscribes: [arms/command, sim/reset], options: {scene}}}
{cameras}
  - {{name: pedal, kind: keyboard-pedal, rate_hz: 60, publishes: [pedal], options: {{tty: {os.ttyname(slave)}}}}}
clients:
  deploy: [arms/command, sim/reset]
""")
    infer, _ = local_policy(checkpoint, "throw the plastic bottles into the bin")
    calls = {"n": 0}

    def presses_e_after_three_chunks(observation, prefix):
        calls["n"] += 1
        if calls["n"] == 5:  # the warm-up call, then three chunks
            os.write(master, b"e")
        return infer(observation, prefix)

    (episode,) = run_station(StationSpec.from_yaml(config), 1, presses_e_after_three_chunks, tmp_path / "out",
                             "pedal", "bottles", "throw the plastic bottles into the bin", 20.0,
                             DeployConfig(hold_s=0.5, deadline_s=10.0))  # a slow machine is not the point
    result = episode.result
    assert result.stop_reason == "e-stop" and result.chunks >= 3
    held = [s.command for s in result.steps if s.phase == "hold"]
    assert len(held) == 15 and all(np.array_equal(h, held[0]) for h in held)  # held, not sent home
    assert (episode.folder / "episode.json").is_file()
    os.close(master)
    os.close(slave)


def test_the_yam_station_config_parses_and_a_missing_driver_names_its_extra():
    from abc_core.robot.nodes import NodeSpec, StationSpec, launch

    spec = StationSpec.from_yaml(Path(__file__).parents[1] / "docs" / "robot" / "yam_station.yaml")
    assert {n.kind for n in spec.nodes} == {"yam-arm", "d405-camera", "pedal", "gello-leader"}
    camera = next(n for n in spec.nodes if n.kind == "d405-camera")
    with pytest.raises(RuntimeError, match=r"node camera-top failed to start(.|\n)*pip install -e '.\[robot\]'"):
        launch(StationSpec("one", (NodeSpec(camera.name, camera.kind, 30, camera.publishes, (), camera.options),)))


@pytest.mark.usefixtures("prefect_harness")
def test_a_pedal_driven_dagger_collection_records_interventions_and_a_round_trains_from_it(checkpoint, workspace):
    """On the sim station: the operator starts the episode with the pedal, takes over after two chunks (the sim
    expert moves the leader arms), hands back after 2.5 s, marks that intervention as discarded and ends the
    episode; the recording has the intervention flagged, and a dagger round trains from it without it."""
    import pty
    import threading

    from abc_core.robot.collect import collect_on_sim_station
    from abc_core.robot.run import local_policy
    from catalog import Catalog
    from flows.dagger_round import dagger_round
    from flows.prepare_data import prepare_data

    master, slave = pty.openpty()
    press = {"key": lambda k: os.write(master, k.encode())}
    infer, _ = local_policy(checkpoint, "throw the plastic bottles into the bin")
    calls = {"n": 0, "handed_back": None}

    def operator_watching(observation, prefix):
        calls["n"] += 1
        if calls["n"] == 3:  # the warm-up, then two chunks: take over, hand back 2.5 s later
            press["key"](" ")
            threading.Timer(2.5, lambda: (calls.update(handed_back=calls["n"]), press["key"](" "))).start()
        elif calls["handed_back"] is not None and calls["n"] == calls["handed_back"] + 2:
            press["key"]("m")  # the intervention was botched: discard it
        elif calls["handed_back"] is not None and calls["n"] == calls["handed_back"] + 3:
            press["key"]("q")  # two chunks after handing back: end the episode
        return infer(observation, prefix)

    out = workspace.data_dir / "collected"
    (episode,) = collect_on_sim_station("bottles:bottles=1", [20003], operator_watching, out, image_size=64,
                                        max_seconds=30, tty=os.ttyname(slave), config=DeployConfig(deadline_s=10.0),
                                        on_wait=lambda seed: press["key"](" "))
    os.close(master)
    os.close(slave)
    assert episode.result.stop_reason == "done"  # ended by the pedal
    flags = np.load(episode.folder / "interventions.npy")
    assert len(episode.interventions) == 1 and 60 <= flags.sum() <= 90  # 2.5 s under the operator
    start, end = episode.interventions[0]
    assert flags[start:end].all() and not flags[:start].any() and not flags[end:].any()
    assert episode.discarded == [[start, end]]  # kept in the recording, flagged
    commands = np.load(episode.folder / "actions.npy")
    assert np.abs(commands[end - 1] - commands[start]).max() > 0.02  # the leader arms moved the followers

    catalog = Catalog(workspace.catalog_path)
    catalog.record_checkpoint("robot/step_1", "robot", 1, "tiny", "adaln", str(checkpoint), None, None, {})
    prepare_data([str(out)], "recorder", "collected-before", category="pick-and-place", val_fraction=0.0,
                 image_size=64)
    row = dagger_round("robot/step_1", "bottles:bottles=1", eval_trials=1, eval_seconds=1.0, image_size=64,
                       previous_datasets=["collected-before"], collected=str(out),
                       train={"steps": 2, "batch_size": 2})
    assert row["episodes"] == 1 and row["intervention_steps"] == int(flags.sum())
    assert "interventions" not in json.loads(row["mixture"])  # the discarded one is not trained on
    assert catalog.checkpoint(row["new_checkpoint"])["parent"] == "robot/step_1"
