"""`abc`: ingest, re-encode, index and query robot-learning data, train, evaluate and improve policies; `abc demo`
runs the whole pipeline in simulation."""

from __future__ import annotations

import json
import os
import sys
from enum import StrEnum
from pathlib import Path

import typer

from abc_cli.data import app as data_app
from abc_cli.data import view as view_command
from abc_cli.evaluation import real_eval as real_eval_app
from abc_cli.evaluation import report as report_app
from abc_cli.evaluation import sim_eval as sim_eval_command
from abc_cli.export import app as export_app
from abc_cli.output import EXIT_NOTHING_DONE, EXIT_SOME_FAILED, console, fail, print_rows, print_table
from abc_cli.robot import app as robot_app
from abc_cli.robot import serve_policy as serve_policy_command
from abc_cli.settings import config_options
from abc_cli.sim import app as sim_app
from abc_core.demo import DemoConfig
from abc_core.train.config import DaggerConfig, FinetuneConfig, TrainConfig
from abc_core.workspace import Workspace

# Prefect reads its settings when first imported: keep its home inside the workspace, and nothing phones home.
os.environ.setdefault("PREFECT_HOME", str(Workspace.from_env().prefect_home))
Path(os.environ["PREFECT_HOME"]).mkdir(parents=True, exist_ok=True)  # Prefect warns when it cannot create it
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
# a temporary server's first start migrates its database: more than the default 20 s on a busy machine
os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "180")
os.environ.setdefault("DO_NOT_TRACK", "1")

app = typer.Typer(help=__doc__, no_args_is_help=True, add_completion=False)
app.add_typer(sim_app, name="sim")
app.add_typer(data_app, name="data")
app.add_typer(export_app, name="export")
app.add_typer(real_eval_app, name="real-eval")
app.add_typer(report_app, name="report")
app.command("sim-eval")(sim_eval_command)
app.command("view")(view_command)
app.add_typer(robot_app, name="robot")
app.command("serve-policy")(serve_policy_command)


@app.callback()
def _log_to_workspace() -> None:
    """Flow and task run logs also go to $ABC_HOME/logs/abc.log."""
    import logging

    import prefect  # noqa: F401 - configures Prefect's loggers, which we then add a file to

    logs = Workspace.from_env().create().logs_dir
    handler = logging.FileHandler(logs / "abc.log")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s %(message)s"))
    handler.setLevel(logging.INFO)
    logging.getLogger().addHandler(handler)  # prefect.flow_runs and prefect.task_runs propagate to the root


class Format(StrEnum):
    auto = "auto"
    abc_mcap = "abc-mcap"
    lerobot = "lerobot"
    recorder = "recorder"


class Runner(StrEnum):
    threads = "threads"
    processes = "processes"
    dask = "dask"


def _check_paths(paths: list[Path], format: Format) -> None:
    from abc_core.formats import detect_format

    for p in paths:
        if not p.exists():
            fail(f"{p}: no such file or directory")
        if format is Format.auto:
            try:
                detect_format(p)
            except ValueError as e:
                fail(str(e))


def _options(mapping: Path | None) -> dict:
    if mapping is None:
        return {}
    try:
        return json.loads(mapping.read_text())
    except (OSError, json.JSONDecodeError) as e:
        fail(f"{mapping}: cannot read the feature mapping ({e})")


FORMAT_OPT = typer.Option(Format.auto, "--format", "-f", help="source format; auto detects it")
DATASET_OPT = typer.Option(None, "--dataset", "-d", help="dataset name (default: the folder's name)")
TASK_OPT = typer.Option(None, "--task", help="task name for every episode (default: from the source)")
CATEGORY_OPT = typer.Option(None, "--category", help="ABC task category of the task(s)")
MAPPING_OPT = typer.Option(None, "--mapping", help="JSON file of format options (LeRobot feature mapping)")
VAL_OPT = typer.Option(0.1, "--val-fraction", help="share of episodes held out for validation, by id")
WORKERS_OPT = typer.Option(2, "--workers", "-j", help="episodes read or encoded at once")
RUNNER_OPT = typer.Option(Runner.threads, "--runner", help="where episodes are read and encoded")
DASK_OPT = typer.Option(None, "--dask-address", help="a Dask scheduler to use instead of a LocalCluster")
CACHE_OPT = typer.Option(None, "--cache", help="s3://bucket/prefix to keep the training cache in (AWS_* env "
                         "variables and AWS_ENDPOINT_URL configure the client)")


def _run_stage(flow, *args) -> None:
    """Run a data flow and print its result. Exit EXIT_NOTHING_DONE when it could do nothing, EXIT_SOME_FAILED
    when some episodes failed (they are recorded in the catalog with their reasons)."""
    from flows.outcome import NothingDone

    try:
        result = flow(*args)
    except NothingDone as e:
        fail(str(e), EXIT_NOTHING_DONE)
    except ValueError as e:  # the source or an argument is not what the stage takes: nothing was recorded
        fail(str(e))
    console.print(result)
    if result["failed"]:
        fail(f"failed episodes: {result['failed']} (`abc status` lists them with their reasons); the others are "
             "done", EXIT_SOME_FAILED)


@app.command()
def ingest(path: Path, format: Format = FORMAT_OPT, dataset: str | None = DATASET_OPT, task: str | None = TASK_OPT,
           category: str | None = CATEGORY_OPT, mapping: Path | None = MAPPING_OPT,
           val_fraction: float = VAL_OPT, workers: int = WORKERS_OPT, runner: Runner = RUNNER_OPT,
           dask_address: str | None = DASK_OPT) -> None:
    """Record the episodes under PATH in the catalog."""
    _check_paths([path], format)
    options = _options(mapping)
    from flows.ingest import ingest as flow
    from tasks.fanout import on_runner

    _run_stage(on_runner(flow, runner.value, workers, dask_address), str(path), format.value, dataset, task, category,
               options, val_fraction)


@app.command()
def reencode(dataset: str | None = DATASET_OPT, workers: int = WORKERS_OPT, runner: Runner = RUNNER_OPT,
             dask_address: str | None = DASK_OPT, image_size: int = typer.Option(224, "--image-size"),
             cache: str | None = CACHE_OPT) -> None:
    """Write the training cache of every ingested episode."""
    from flows.reencode import reencode as flow
    from tasks.fanout import on_runner

    _run_stage(on_runner(flow, runner.value, workers, dask_address), dataset, image_size, workers, cache)


@app.command()
def index(dataset: str | None = DATASET_OPT, workers: int = WORKERS_OPT, runner: Runner = RUNNER_OPT,
          dask_address: str | None = DASK_OPT) -> None:
    """Verify encoded episodes through the frame index and refresh norm stats."""
    from flows.index import index as flow
    from tasks.fanout import on_runner

    _run_stage(on_runner(flow, runner.value, workers, dask_address), dataset)


@app.command("prepare-data")
def prepare_data(paths: list[Path], format: Format = FORMAT_OPT, dataset: str | None = DATASET_OPT,
                 task: str | None = TASK_OPT, category: str | None = CATEGORY_OPT,
                 mapping: Path | None = MAPPING_OPT, val_fraction: float = VAL_OPT, workers: int = WORKERS_OPT,
                 runner: Runner = RUNNER_OPT, dask_address: str | None = DASK_OPT,
                 cache: str | None = CACHE_OPT) -> None:
    """ingest → re-encode → index for each PATH."""
    _check_paths(paths, format)
    options = _options(mapping)
    from flows.outcome import NothingDone
    from flows.prepare_data import prepare_data as flow

    try:
        result = flow([str(p) for p in paths], format.value, dataset, task, category, options, val_fraction,
                      workers=workers, runner=runner.value, dask_address=dask_address, cache=cache)
    except NothingDone as e:
        status()
        fail(str(e), EXIT_NOTHING_DONE)
    except ValueError as e:
        fail(str(e))
    status()
    if result["summary"]["failures"]:
        fail(f"failed episodes: {result['summary']['failures']} (listed above with their reasons); the others are "
             "ready", EXIT_SOME_FAILED)


@app.command()
def sql(query: str, csv: Path | None = typer.Option(None, "--csv"), json_: Path | None = typer.Option(None, "--json"),
        parquet: Path | None = typer.Option(None, "--parquet")) -> None:
    """Query the catalog: one SELECT, read-only, without file or network access (export with --csv, --json or
    --parquet; `-` writes to stdout). Views: hours_by_task, hours_by_category, hours_by_operator, annotated_hours."""
    import duckdb

    from catalog import Catalog, ReadOnlyViolation

    catalog = Catalog(Workspace.from_env().catalog_path)
    try:
        columns, rows = catalog.query(query)
    except ReadOnlyViolation as e:
        fail(f"refused: {e}")
    except duckdb.Error as e:
        fail(str(e))
    if csv or parquet or json_:
        import pyarrow as pa
        import pyarrow.csv as pcsv
        import pyarrow.parquet as pq

        def sink(path: Path):
            return sys.stdout.buffer if str(path) == "-" else path

        table = pa.table({c: [r[i] for r in rows] for i, c in enumerate(columns)})
        if csv:
            pcsv.write_csv(table, sink(csv))
        if parquet:
            pq.write_table(table, sink(parquet))
        if json_:
            text = json.dumps([dict(zip(columns, r, strict=True)) for r in rows], default=str, indent=1)
            if str(json_) == "-":
                sys.stdout.write(text + "\n")
            else:
                json_.write_text(text)
        if "-" in (str(csv), str(parquet), str(json_)):
            return  # stdout holds the export alone
    print_table(columns, rows)


@app.command()
def status() -> None:
    """Episodes by dataset and status, hours by task and operator, and every failure with its reason."""
    from catalog import Catalog

    catalog = Catalog(Workspace.from_env().catalog_path)
    summary = catalog.status()
    print_rows(summary["by_status"], title="episodes")
    print_rows(catalog.view("hours_by_task"), title="hours by task")
    print_rows(catalog.view("hours_by_operator"), title="hours by operator")
    if summary["failures"]:
        print_rows(summary["failures"], title="failures")


def _mixture(text: str | None) -> dict[str, float] | None:
    if not text:
        return None
    try:
        return {k: float(v) for k, v in (part.split("=") for part in text.split(","))}
    except ValueError:
        fail(f"--mixture {text!r}: expected name=weight,name=weight")


@app.command("train")
@config_options(TrainConfig)
def train_cmd(dataset: list[str] = typer.Option([], "--dataset", "-d", help="datasets to train on (default: all)"),
              where: str | None = typer.Option(None, "--where", help="SQL predicate over usable_episodes"),
              mixture: str | None = typer.Option(None, "--mixture", help='dataset weights, e.g. "a=0.8,b=0.2"'),
              model: str = typer.Option("dit", "--model", help="the policy family: dit (ABC-DiT) or vla (ABC-VLA)"),
              preset: str = typer.Option("tiny", "--preset", help="ABC-DiT: tiny, S, B, L or xL; ABC-VLA: tiny or 4b"),
              backbone: str | None = typer.Option(None, "--backbone", help="vit or resnet (default: the preset's)"),
              conditioning: str | None = typer.Option(
                  None, "--conditioning", "--connector", help="ABC-DiT: xattn, adaln or both; ABC-VLA's connector: "
                  "adaln, xattn or xattn-fast (default: the preset's)"),
              max_prefix: int = typer.Option(7, "--max-prefix", help="training-time RTC prefix 0..N"),
              action_space: str | None = typer.Option(
                  None, "--action-space", help="joint (ABC's joint targets) or tool (tool-point poses, inverse "
                  "kinematics when run); default: the preset's"),
              vision_weights: str | None = typer.Option(None, "--vision-weights", help="DINOv3/CLIP weights file"),
              text_weights: str | None = typer.Option(None, "--text-weights", help="CLIP folder (HF layout)"),
              vlm_weights: str | None = typer.Option(None, "--vlm-weights", help="ABC-VLA: a local Gemma 3 folder "
                                                     "(Hugging Face layout: config, safetensors, tokenizer)"),
              nproc: int = typer.Option(1, "--nproc", help="DDP processes (torchrun)"),
              run_name: str | None = typer.Option(None, "--run-name", help="default: derived from the parameters"),
              data_of: str | None = typer.Option(None, "--data-of", help="train on exactly what this run selected "
                                                 "(as it was, whatever was edited since)"),
              train: TrainConfig = TrainConfig()) -> None:
    """Pretrain ABC-DiT or ABC-VLA on catalog episodes (the `pretrain` flow); a rerun with the same parameters
    resumes."""
    from abc_core.models.policy import FAMILIES
    from abc_core.models.policy import preset as model_preset

    if model not in FAMILIES:
        fail(f"--model {model}: expected one of {', '.join(FAMILIES)}")
    if model == "vla" and not preset.startswith("vla-"):
        preset = f"vla-{preset}"
    weights = _mixture(mixture)
    try:  # a bad preset, conditioning or VLM folder is refused here, before a flow run starts
        model_preset(preset, backbone, max_prefix=max_prefix, conditioning=conditioning, vlm_weights=vlm_weights,
                     action_space=action_space)
    except ValueError as e:
        fail(str(e))
    from flows.pretrain import pretrain

    try:
        summary = pretrain(dataset or None, where, weights, preset, backbone, conditioning, max_prefix,
                           vision_weights, text_weights, nproc, run_name, train=train, data_of=data_of,
                           vlm_weights=vlm_weights, policy={"action_space": action_space} if action_space else None)
    except ValueError as e:
        fail(str(e))
    console.print(summary)


@app.command()
@config_options(FinetuneConfig)
def finetune(checkpoint: str = typer.Argument(..., help="catalog id of the parent, e.g. run/step_0002000"),
             dataset: list[str] = typer.Option([], "--dataset", "-d"),
             where: str | None = typer.Option(None, "--where", help="SQL predicate over usable_episodes"),
             nproc: int = typer.Option(1, "--nproc"), run_name: str | None = typer.Option(None, "--run-name"),
             train: FinetuneConfig = FinetuneConfig()) -> None:
    """Finetune a checkpoint on SQL-selected episodes (the `finetune` flow); its checkpoints record the parent."""
    from catalog import Catalog

    try:
        Catalog(Workspace.from_env().create().catalog_path).checkpoint(checkpoint)
    except KeyError as e:
        fail(str(e).strip("'\""))
    from flows.finetune import finetune as flow

    console.print(flow(checkpoint, dataset or None, where, nproc=nproc, run_name=run_name, train=train))


@app.command()
@config_options(DaggerConfig)
def dagger(checkpoint: str | None = typer.Argument(None, help="where to start (default: the last round's result)"),
           task: str = typer.Option("bottles:bottles=1", "--task", "-t"),
           episodes: int = typer.Option(4, "--episodes", "-n"), eval_trials: int = typer.Option(4, "--eval-trials"),
           stall_s: float | None = typer.Option(None, "--stall-s", help="the expert takes over after this long (s) "
                                                "without progress; default: the task's own"),
           push_m: float | None = typer.Option(None, "--push-m", help="the expert takes over when the policy has "
                                               "pushed an object this far (m) along the table; default: never"),
           miss_s: float | None = typer.Option(None, "--miss-s", help="the expert takes over when a hand the policy "
                                               "closed still holds nothing this long (s) after; default: the task's "
                                               "own, 0: never"),
           workers: int = typer.Option(2, "--workers", "-j", help="rollout and trial processes"),
           collected: Path | None = typer.Option(None, "--collected", help="episodes collected on a station "
                                                 "(abc robot dagger) to train from, instead of sim rollouts"),
           train: DaggerConfig = DaggerConfig()) -> None:
    """One DAgger round (the `dagger-round` flow): rollouts in simulation with the expert watching, or the
    episodes collected on a station; 80:10:10 training from the checkpoint, sim scores before and after, all in
    the catalog."""
    from flows.dagger_round import dagger_round

    try:
        row = dagger_round(checkpoint, task, episodes, eval_trials=eval_trials, stall_s=stall_s,
                           push_m=push_m, miss_s=miss_s, workers=workers, train=train,
                           collected=str(collected) if collected else None)
    except (KeyError, ValueError) as e:
        fail(str(e).strip("'\""))
    console.print(row)


@app.command()
def serve(port: int = typer.Option(4200, "--port", help="the Prefect server's port on 127.0.0.1")) -> None:
    """A local Prefect server serving every deployment in prefect.yaml; Ctrl-C stops it."""
    from abc_cli.serve import run

    ws = Workspace.from_env().create()
    raise typer.Exit(run(port, ws.prefect_home))


@app.command()
@config_options(DemoConfig, "settings")
def demo(settings: DemoConfig) -> None:
    """The whole DAG on this machine: sim demonstrations → prepare-data → pretrain → sim-eval → real-eval queue →
    finetune → a DAgger round → sim-eval, then the report. A rerun resumes where the last one stopped."""
    from flows.demo import demo as flow

    ws = Workspace.from_env().create()
    result = flow(settings)
    status()
    from catalog import Catalog

    catalog = Catalog(ws.catalog_path)
    print_rows(catalog.scores(), title="scores")
    print_rows(catalog.real_trials(), title="real-robot queue (abc real-eval next)")
    console.print(f"\nsucceeded on a held-out trial: {', '.join(result['succeeded']) or 'none of the checkpoints'}")
    console.print(f"\nworkspace: {ws.root}\ncatalog:   {ws.catalog_path}\nreport:    {result['report']}\n"
                  f"videos:    {result['videos']}\n"
                  'try:       abc sql "SELECT * FROM checkpoint_lineage"   ·   abc serve   ·   abc real-eval next')


if __name__ == "__main__":
    app()
