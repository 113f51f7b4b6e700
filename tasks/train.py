"""Training tasks: choose the data in the catalog, fix the run's norm stats, run the job (in this process or under
torchrun) recording it in the catalog, publish the run's curves and checkpoints as artifacts. `run_training` is
the path every training flow (pretrain, finetune, a DAgger round) ends with.

`python -m tasks.train JOB.json --catalog F` is what torchrun starts on every rank."""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import subprocess
import sys
from dataclasses import dataclass, replace
from pathlib import Path

from prefect import get_run_logger, task
from prefect.artifacts import create_markdown_artifact, create_table_artifact
from prefect.cache_policies import NONE

from abc_core.data.dataset import EpisodeRef
from abc_core.data.norm import compute_norm_stats
from abc_core.formats.source import source_path
from abc_core.models.policy import PolicyConfig
from abc_core.sim.demos import recorded_task
from abc_core.train import TrainConfig, TrainJob, train
from abc_core.train.checkpoint import read_policy_config
from abc_core.video.cache import CacheEpisode
from abc_core.workspace import Workspace
from catalog import Catalog


def digest(spec: dict) -> str:
    """A short stable hash of a set of parameters, so a rerun with the same ones finds the same run."""
    return hashlib.sha1(json.dumps(spec, sort_keys=True, default=str).encode()).hexdigest()[:8]


def run_id_for(kind: str, preset: str, conditioning: str, spec: dict) -> str:
    return f"{kind}-{preset}-{conditioning}-{digest(spec)}"


@dataclass(frozen=True)
class Parent:
    """The checkpoint a run continues: its catalog id, folder and policy config."""

    checkpoint_id: str
    path: str
    policy: PolicyConfig


def parent_checkpoint(checkpoint_id: str) -> Parent:
    row = Catalog(Workspace.from_env().catalog_path).checkpoint(checkpoint_id)
    if not row["path"]:
        raise ValueError(f"checkpoint {checkpoint_id} was pruned: its files are gone")
    return Parent(checkpoint_id, row["path"], read_policy_config(row["path"]))


@task(name="select-training-data", cache_policy=NONE)
def select_training_data(where: str | None, datasets: list[str] | None,
                         mixture: dict[str, float] | None) -> dict:
    """The indexed train and val episodes matching the selection (a mixture's datasets included)."""
    catalog = Catalog(Workspace.from_env().catalog_path)
    names = list(datasets or []) + [d for d in (mixture or {}) if d not in (datasets or [])]
    train_rows = catalog.select_episodes(where, datasets=names or None, split="train")
    val_rows = catalog.select_episodes(where, datasets=names or None, split="val")
    if not train_rows:
        raise ValueError(f"no indexed training episodes match where={where!r} datasets={names or 'all'}")
    get_run_logger().info("%d train and %d val episodes", len(train_rows), len(val_rows))
    return {"train": train_rows, "val": val_rows}


@task(name="recorded-training-data", cache_policy=NONE)
def recorded_training_data(run_id: str) -> dict:
    """The train and val episode windows another run selected, as the catalog recorded them when it started, and
    the mixture it drew them by."""
    catalog = Catalog(Workspace.from_env().catalog_path)
    data = catalog.run_episodes(run_id)
    try:
        data["mixture"] = json.loads(catalog.run(run_id)["selection"] or "{}").get("mixture")
    except KeyError:  # it recorded its selection but stopped before training started
        data["mixture"] = None
    get_run_logger().info("%s's selection: %d train and %d val episode windows", run_id, len(data["train"]),
                          len(data["val"]))
    return data


@task(name="norm-stats", cache_policy=NONE)
def run_norm_stats(run_dir: str, train_rows: list[dict], parent_path: str | None, action_space: str = "joint") -> str:
    """The run's norm_stats.json: over its train episodes' windows in the policy's action space, or its parent's (a
    continued policy keeps its normalization). Fixed for the run: a resumed run keeps the stats it started with."""
    path = Path(run_dir) / "norm_stats.json"
    if not path.is_file():
        if parent_path:
            text = (Path(parent_path) / "norm_stats.json").read_text()
        else:
            text = json.dumps(compute_norm_stats((CacheEpisode(r["cache_uri"]).states_actions()[
                r.get("start", 0):r.get("stop")] for r in train_rows), space=action_space).to_json())
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(text)
        tmp.replace(path)
    return str(path)


@task(name="train-policy", cache_policy=NONE)
def train_policy(job_json: dict, catalog_path: str, nproc: int = 1) -> dict:
    """Run the job here, or with `nproc` > 1 under torchrun (DDP); either way a rerun resumes it."""
    job = TrainJob.from_json(job_json)
    if nproc <= 1:
        return train(job, progress=True, recorder=Catalog(Path(catalog_path)))
    spec = job.save(Path(job.run_dir) / "job.json")
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(nproc),
               "-m", "tasks.train", str(spec), "--catalog", catalog_path]
    get_run_logger().info("launching %s", " ".join(command))
    out = subprocess.run(command, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    if out.returncode != 0:
        raise RuntimeError(f"torchrun exited with {out.returncode}: {out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


@task(name="publish-run", cache_policy=NONE)
def publish_run(run_id: str, run_dir: str) -> list[dict]:
    table = Catalog(Workspace.from_env().catalog_path).run_checkpoints(run_id)
    key = "".join(c if c.isalnum() else "-" for c in run_id.lower())
    create_table_artifact(key=f"checkpoints-{key}", table=table, description=f"checkpoints of {run_id}")
    curves = Path(run_dir) / "loss_curves.png"
    create_markdown_artifact(key=f"loss-curves-{key}", markdown=(
        f"# {run_id}\n\nLoss curves: `{curves}`\n\nTensorBoard: `tensorboard --logdir {Path(run_dir) / 'tensorboard'}`"
        f"\n\n![loss curves]({curves.as_uri()})\n"), description="training curves")
    return table


def recorded_sim_task(catalog: Catalog, rows: list[dict]) -> str | None:
    """The sim task every one of these episodes was recorded in, where they all are simulator demonstrations in
    our recorder format on this disk and agree (what a vision stage's placement renders are made of); else None."""
    sources = catalog.rows("SELECT DISTINCT source_uri, source_format FROM episodes JOIN (SELECT "
                           "unnest(?::VARCHAR[]) AS dataset, unnest(?::VARCHAR[]) AS episode_id) USING (dataset, "
                           "episode_id)", [[r["dataset"] for r in rows], [r["episode_id"] for r in rows]])
    if not sources or any(s["source_format"] != "recorder" or not s["source_uri"].startswith("file://")
                          for s in sources):
        return None
    folders = [source_path(s["source_uri"])[0] for s in sources]
    found = {recorded_task(f) if (f / "episode.json").is_file() else None for f in folders}  # None: moved since
    return found.pop() if len(found) == 1 else None


def run_training(kind: str, run_id: str, policy: PolicyConfig, config: TrainConfig, data: dict, *,
                 mixture: dict[str, float] | None, selection: dict, parent: Parent | None = None,
                 nproc: int = 1) -> dict:
    """Norm stats, the job, training, the artifacts: a run of `policy` on `data` ({"train", "val"} episode rows),
    from scratch or continuing `parent`."""
    ws = Workspace.from_env().create()
    run_dir = str(ws.run_dir(run_id))
    catalog = Catalog(ws.catalog_path)
    catalog.record_run_episodes(run_id, data)  # what it selected, kept whatever is edited later
    if kind == "pretrain" and config.placement_task is None and config.placement_renders != 0:
        task_spec = recorded_sim_task(catalog, data["train"])
        if task_spec:
            get_run_logger().info("%s: the demonstrations were recorded in %s, which the vision stage's placement "
                                  "renders are made of", run_id, task_spec)
            config = replace(config, placement_task=task_spec)
    norm_stats = run_norm_stats(run_dir, data["train"], parent.path if parent else None, policy.action_space)
    job = TrainJob(run_id=run_id, run_dir=run_dir, policy=policy, train=config,
                   train_episodes=[EpisodeRef(**r) for r in data["train"]],
                   val_episodes=[EpisodeRef(**r) for r in data["val"]], norm_stats=norm_stats, kind=kind,
                   parent=parent.checkpoint_id if parent else None, init_from=parent.path if parent else None,
                   mixture=mixture, selection=selection)
    summary = train_policy(job.to_json(), str(ws.catalog_path), nproc)
    publish_run(run_id, run_dir)
    return summary


def main() -> None:
    """One rank of a torchrun launch: the job, recorded in the catalog by rank 0."""
    parser = argparse.ArgumentParser(description="run one rank of a training job, recording it in the catalog")
    parser.add_argument("job", help="a TrainJob JSON file")
    parser.add_argument("--catalog", required=True, help="the catalog file")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s %(message)s")
    summary = train(TrainJob.load(args.job), progress=False, recorder=Catalog(Path(args.catalog)))
    if os.environ.get("RANK", "0") == "0":  # one summary line, rank 0's: every rank's would interleave
        print(json.dumps(summary), flush=True)


if __name__ == "__main__":
    main()
