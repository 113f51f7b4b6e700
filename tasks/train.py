"""Training tasks: choose the data in the catalog and write the job, run it (in this process or under torchrun),
publish the run's curves and checkpoints as artifacts."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

from prefect import get_run_logger, task
from prefect.artifacts import create_markdown_artifact, create_table_artifact
from prefect.cache_policies import NONE

from abc_core.data.dataset import EpisodeRef
from abc_core.data.norm import compute_norm_stats
from abc_core.models.policy import PolicyConfig
from abc_core.train import TrainConfig, TrainJob, train
from abc_core.video.cache import CacheEpisode
from catalog import Catalog


def run_id_for(kind: str, preset: str, conditioning: str, spec: dict) -> str:
    """A stable name for a set of parameters, so a rerun of the same flow resumes the same run."""
    digest = hashlib.sha1(json.dumps(spec, sort_keys=True, default=str).encode()).hexdigest()[:8]
    return f"{kind}-{preset}-{conditioning}-{digest}"


@task(name="select-training-data", cache_policy=NONE)
def select_training_data(catalog_path: str, run_dir: str, where: str | None, datasets: list[str] | None,
                         mixture: dict[str, float] | None, norm_stats: str | None = None) -> dict:
    """The indexed train and val episodes matching the selection, and the run's norm stats: over the train
    episodes, or a copy of `norm_stats` (a finetune keeps its parent's normalization)."""
    catalog = Catalog(Path(catalog_path))
    names = list(datasets or []) + [d for d in (mixture or {}) if d not in (datasets or [])]
    train_rows = catalog.select_episodes(where, datasets=names or None, split="train")
    val_rows = catalog.select_episodes(where, datasets=names or None, split="val")
    if not train_rows:
        raise ValueError(f"no indexed training episodes match where={where!r} datasets={names or 'all'}")
    norm_path = Path(run_dir) / "norm_stats.json"
    if not norm_path.is_file():  # fixed for the run: a resumed run keeps the stats it started with
        if norm_stats:
            text = Path(norm_stats).read_text()
        else:
            text = json.dumps(compute_norm_stats(CacheEpisode(r["cache_uri"]).states_actions()
                                                 for r in train_rows).to_json())
        norm_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = norm_path.with_suffix(".tmp")
        tmp.write_text(text)
        tmp.replace(norm_path)
    get_run_logger().info("%d train and %d val episodes", len(train_rows), len(val_rows))
    return {"train": train_rows, "val": val_rows, "norm_stats": str(norm_path)}


@task(name="train-policy", cache_policy=NONE)
def train_policy(job_json: dict, nproc: int = 1) -> dict:
    """Run the job here, or with `nproc` > 1 under torchrun (DDP); either way a rerun resumes it."""
    job = TrainJob.from_json(job_json)
    if nproc <= 1:
        return train(job, progress=True)
    spec = job.save(Path(job.run_dir) / "job.json")
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(nproc),
               "-m", "abc_core.train", str(spec), "--no-progress"]
    get_run_logger().info("launching %s", " ".join(command))
    out = subprocess.run(command, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    if out.returncode != 0:
        raise RuntimeError(f"torchrun exited with {out.returncode}: {out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


@task(name="publish-run", cache_policy=NONE)
def publish_run(catalog_path: str, run_id: str, run_dir: str) -> list[dict]:
    catalog = Catalog(Path(catalog_path))
    rows = catalog.rows("SELECT checkpoint_id, step, path IS NOT NULL AS kept, metrics FROM checkpoints "
                        "WHERE run_id = ? ORDER BY step", [run_id])
    table = [{"checkpoint": r["checkpoint_id"], "step": r["step"], "kept": r["kept"],
              **{k: round(v, 4) for k, v in json.loads(r["metrics"] or "{}").items()}} for r in rows]
    key = "".join(c if c.isalnum() else "-" for c in run_id.lower())
    create_table_artifact(key=f"checkpoints-{key}", table=table, description=f"checkpoints of {run_id}")
    curves = Path(run_dir) / "loss_curves.png"
    create_markdown_artifact(key=f"loss-curves-{key}", markdown=(
        f"# {run_id}\n\nLoss curves: `{curves}`\n\nTensorBoard: `tensorboard --logdir {Path(run_dir) / 'tensorboard'}`"
        f"\n\n![loss curves]({curves.as_uri()})\n"), description="training curves")
    return table


def make_job(run_id: str, run_dir: str, policy: PolicyConfig, train_config: TrainConfig, data: dict,
             catalog_path: str, kind: str, mixture: dict | None, selection: dict, parent: str | None = None,
             init_from: str | None = None) -> dict:
    refs = lambda rows: [EpisodeRef(**r) for r in rows]  # noqa: E731
    return TrainJob(run_id=run_id, run_dir=run_dir, policy=policy, train=train_config,
                    train_episodes=refs(data["train"]), val_episodes=refs(data["val"]),
                    norm_stats=data["norm_stats"], catalog=catalog_path, kind=kind, parent=parent,
                    init_from=init_from, mixture=mixture, selection=selection).to_json()
