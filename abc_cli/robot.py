"""`abc serve-policy` and `abc robot ...`: a checkpoint behind the openpi policy protocol, and running policies on
a station."""

from __future__ import annotations

import logging
from datetime import datetime
from pathlib import Path

import typer

from abc_cli.output import console, fail, print_table
from abc_core.cores import free_cores
from abc_core.sim import STATION_BLOCK, STATION_SEED
from abc_core.workspace import Workspace

app = typer.Typer(help="Run policies on a station (simulated or a YAM bimanual station).", no_args_is_help=True,
                  add_completion=False)


def checkpoint_folder(checkpoint: str) -> Path:
    """A checkpoint folder given as a path, or a catalog id (e.g. run/step_0002000)."""
    path = Path(checkpoint)
    if (path / "config.json").is_file():
        return path
    from catalog import Catalog

    try:
        row = Catalog(Workspace.from_env().create().catalog_path).checkpoint(checkpoint)
    except KeyError as e:
        fail(f"{checkpoint}: neither a checkpoint folder nor a checkpoint id in the catalog ({e.args[0]})")
    if not row["path"] or not (Path(row["path"]) / "config.json").is_file():
        fail(f"checkpoint {checkpoint}: its files are gone (pruned or moved: {row['path']})")
    return Path(row["path"])


def serve_policy(checkpoint: str = typer.Argument(..., help="a checkpoint id of the catalog, or its folder"),
                 port: int = typer.Option(8000, "--port"),
                 host: str = typer.Option("127.0.0.1", "--host", help="0.0.0.0 to serve other machines"),
                 api_key: str | None = typer.Option(None, "--api-key", envvar="ABC_POLICY_API_KEY",
                                                    help="required of every client as 'Authorization: Api-Key K'"),
                 prompt: str | None = typer.Option(None, "--prompt", help="for observations that carry none"),
                 device: str = typer.Option("cpu", "--device", help="cpu, cuda, cuda:1 (bf16 on a GPU with it)"),
                 compile_: bool = typer.Option(False, "--compile", help="torch.compile the action head (fullgraph)"),
                 steps: int = typer.Option(10, "--steps", help="Euler steps per chunk"),
                 threads: int | None = typer.Option(None, "--threads", help="torch threads (default: the cores "
                                                    "this process may run on that others leave free)")) -> None:
    """Serve a checkpoint over openpi's websocket protocol (msgpack-numpy; metadata on connect, /healthz)."""
    import torch

    from abc_core.robot.policy_server import PolicyServer, ServedPolicy

    requests = logging.getLogger("abc.policy_server")  # every request with its latency: to stderr and abc.log
    requests.setLevel(logging.INFO)
    stderr = logging.StreamHandler()
    stderr.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    requests.addHandler(stderr)
    torch.set_num_threads(threads or free_cores())
    folder = checkpoint_folder(checkpoint)
    served = ServedPolicy(folder, prompt=prompt, steps=steps, device=device, compile=compile_)
    server = PolicyServer(served, host, port, api_key)
    console.print(f"serving {folder} at {server.url} (health: http://{host}:{server.port}/healthz"
                  f"{', api key required' if api_key else ''}); Ctrl-C stops it")
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass


POLICY_OPT = typer.Option(None, "--policy", help="ws://HOST:PORT of a policy server")
CHECKPOINT_OPT = typer.Option(None, "--checkpoint", help="or a checkpoint (id or folder) run here")
API_KEY_OPT = typer.Option(None, "--api-key", envvar="ABC_POLICY_API_KEY")
TASK_OPT = typer.Option("bottles:bottles=1", "--task", help='the task, e.g. "bottles:bottles=1" (on a real station: '
                        "its name, with --prompt)")
PROMPT_OPT = typer.Option(None, "--prompt", help="the instruction (default: the sim task's)")
DEADLINE_OPT = typer.Option(1.0, "--deadline", help="seconds without an action before the policy counts as lost "
                            "(the arms hold, then go home)")


def _station(station: str):
    """None for the simulated station, else the StationSpec of a YAML file."""
    from abc_core.robot.nodes import StationSpec

    if station == "sim":
        return None
    try:
        return StationSpec.from_yaml(Path(station))
    except (OSError, ValueError) as e:
        fail(f"--station {station}: {e}")


def _task_and_policy(task: str, prompt: str | None, policy: str | None, checkpoint: str | None,
                     api_key: str | None, sim: bool):
    """(task name, its category or None, the prompt, the policy as an Infer, its metadata)."""
    from abc_core.robot.run import local_policy, remote_policy
    from abc_core.sim.tasks import TASKS, parse_task

    if (policy is None) == (checkpoint is None):
        fail("give one of --policy ws://HOST:PORT or --checkpoint ID")
    name, options = parse_task(task)
    if sim and name not in TASKS:
        fail(f"--task {task}: the sim station runs the sim tasks ({', '.join(TASKS)})")
    sim_task = TASKS[name](**options) if name in TASKS else None
    prompt = prompt or (sim_task.prompt if sim_task else None)
    if not prompt:
        fail(f"--task {task}: not a sim task, so --prompt must say what to do")
    try:
        infer, meta = (remote_policy(policy, prompt, api_key) if policy else
                       local_policy(checkpoint_folder(checkpoint), prompt))
    except Exception as e:
        fail(str(e))
    console.print(f"policy: {meta.get('checkpoint', policy)} ({meta.get('preset', '?')}, chunk "
                  f"{meta.get('action_horizon')})")
    return name, sim_task.category if sim_task else None, prompt, infer, meta


@app.command("run")
def run(station: str = typer.Option("sim", "--station", help="sim (the simulated station's nodes), or a station's "
                                    "YAML (docs/robot/yam_station.yaml; its devices need the robot extra)"),
        policy: str | None = POLICY_OPT, checkpoint: str | None = CHECKPOINT_OPT, api_key: str | None = API_KEY_OPT,
        task: str = TASK_OPT, prompt: str | None = PROMPT_OPT,
        seed: int = typer.Option(STATION_SEED, "--seed", help="sim: the first scene's seed"),
        episodes: int = typer.Option(1, "--episodes", "-n"),
        seconds: float | None = typer.Option(None, "--seconds", help="cap on an episode (default: the sim task's "
                                             "limit; 60 s on a real station)"),
        out: Path | None = typer.Option(None, "--out", help="where episodes are recorded (default: the workspace's "
                                        "data/robot)"),
        dataset: str | None = typer.Option(None, "--dataset", help="ingest the episodes into this dataset after"),
        image_size: int = typer.Option(224, "--image-size", help="sim: the cameras' resolution"),
        horizon: int = typer.Option(8, "--horizon", help="new actions executed from each chunk"),
        deadline: float = DEADLINE_OPT) -> None:
    """Deploy a policy on a station: asynchronous chunks at 30 Hz through the safety layer, every episode recorded.
    Ctrl-C is the e-stop (the arms hold), as is the pedal's e-stop button; a second Ctrl-C quits."""
    import signal

    from abc_core.robot.deploy import DeployConfig
    from abc_core.robot.run import run_sim_station, run_station, summary

    spec = _station(station)
    name, category, prompt, infer, _ = _task_and_policy(task, prompt, policy, checkpoint, api_key, spec is None)
    out = out or Workspace.from_env().create().data_dir / "robot"
    pressed = []

    def estop(signum, frame):
        if pressed:
            raise KeyboardInterrupt
        pressed.append(True)
        console.print("e-stop: holding (Ctrl-C again to quit)")

    previous = signal.signal(signal.SIGINT, estop)
    rows = []
    try:
        config = DeployConfig(horizon=horizon, deadline_s=deadline)
        prefix = f"robot-{datetime.now().strftime('%Y%m%d-%H%M%S')}"
        extra = {"policy": policy or str(checkpoint)}
        if spec is None:
            done = run_sim_station(task, list(range(seed, seed + episodes)), infer, out, prefix, image_size, seconds,
                                   config, estop=lambda: bool(pressed), extra=extra)
        else:
            done = run_station(spec, episodes, infer, out, prefix, name, prompt, seconds or 60.0, config,
                               estop=lambda: bool(pressed), extra=extra,
                               between=lambda i: typer.prompt(f"reset the scene for episode {i + 1}, then Enter",
                                                              default="", show_default=False))
        for ep in done:
            s = summary(ep.result)
            score = f"{ep.score}/{ep.max_score}" if ep.score is not None else "-"
            rows.append([ep.folder.name, score, s["stop_reason"], s["steps"], s["chunks"],
                         f"{s['latency_ms_p50']:.0f}", s["prefix_max"], s["clamped_steps"]])
    finally:
        signal.signal(signal.SIGINT, previous)
    print_table(["episode", "score", "stop", "steps", "chunks", "latency ms (p50)", "prefix", "clamped"],
                rows, f"{len(rows)} episode(s) on the {spec.name if spec else 'sim'} station, recorded in {out}")
    if dataset:
        from flows.prepare_data import prepare_data

        prepare_data([str(ep.folder) for ep in done], "recorder", dataset, category=category)
        console.print(f"ingested into dataset {dataset}")


@app.command("dagger")
def dagger(station: str = typer.Option("sim", "--station", help="sim, or a station's YAML with leader arms and a "
                                       "pedal"),
           policy: str | None = POLICY_OPT, checkpoint: str | None = CHECKPOINT_OPT,
           api_key: str | None = API_KEY_OPT, task: str = TASK_OPT, prompt: str | None = PROMPT_OPT,
           seed: int = typer.Option(STATION_SEED + 2 * STATION_BLOCK, "--seed", help="sim: the first scene's seed"),
           episodes: int = typer.Option(1, "--episodes", "-n"),
           seconds: float | None = typer.Option(None, "--seconds", help="cap on an episode (default: the sim "
                                                "task's limit; 120 s on a real station)"),
           leader: str = typer.Option("careful", "--leader", help="sim: the expert's style, moving the leader arms"),
           tty: str = typer.Option("/dev/tty", "--tty", help="sim: the terminal whose keys are the pedal"),
           out: Path | None = typer.Option(None, "--out", help="default: the workspace's data/robot-dagger/<time>"),
           image_size: int = typer.Option(224, "--image-size"),
           deadline: float = DEADLINE_OPT) -> None:
    """Collect DAgger episodes with the pedal (on the sim station, keys on the terminal): space starts an episode
    and toggles between the policy and you (the leader arms; on the sim station moved by the sim expert), m marks
    the intervention as discarded, q ends the episode, e is the e-stop. Then train a round from them:
    abc dagger CHECKPOINT --collected OUT."""
    from abc_core.robot.collect import collect_episodes, collect_on_sim_station
    from abc_core.robot.deploy import DeployConfig
    from abc_core.robot.nodes import launch
    from abc_core.robot.station import StationRobot

    spec = _station(station)
    name, _, prompt, infer, _ = _task_and_policy(task, prompt, policy, checkpoint, api_key, spec is None)
    out = out or Workspace.from_env().create().data_dir / "robot-dagger" / datetime.now().strftime("%Y%m%d-%H%M%S")
    config = DeployConfig(deadline_s=deadline)
    if spec is None:
        done = collect_on_sim_station(
            task, list(range(seed, seed + episodes)), infer, out, image_size, seconds, config, leader, tty,
            on_wait=lambda s: console.print(f"seed {s}: press space to start (q to stop collecting)"))
    else:
        with launch(spec) as running:
            robot = StationRobot(running)
            robot.wait_ready()
            stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
            done = collect_episodes(
                robot, infer, out, [f"{stamp}-{i:03d}" for i in range(episodes)], name, prompt,
                round((seconds or 120.0) * 30), config,
                before=lambda label: console.print(f"{label}: set the scene, then press the pedal's toggle"),
                extra=lambda label: {"station": spec.name})
    print_table(["episode", "stop", "steps", "intervention steps", "interventions", "discarded"],
                [[c.folder.name, c.result.stop_reason, len(c.result.steps), c.intervention_steps,
                  len(c.interventions), len(c.discarded)] for c in done], f"collected in {out}")
    if done:
        console.print(f"train a round from them: abc dagger CHECKPOINT --collected {out}")
