"""prefect.yaml: every deployment's entrypoint is a flow of that name whose parameters validate."""

from importlib import import_module
from pathlib import Path

import yaml
from prefect import Flow

ROOT = Path(__file__).parent.parent


def test_every_entrypoint_resolves_to_a_flow_and_its_parameters_validate():
    spec = yaml.safe_load((ROOT / "prefect.yaml").read_text())
    names = set()
    for d in spec["deployments"]:
        file, func = d["entrypoint"].split(":")
        flow = getattr(import_module(file.removesuffix(".py").replace("/", ".")), func)
        assert isinstance(flow, Flow), d["entrypoint"]
        names.add(f"{flow.name}/{d['name']}")
        flow.validate_parameters(d.get("parameters", {}) | ({"path": "/data"} if flow.name == "ingest" else {}))
    assert names == {"prepare-data/default", "ingest/default", "reencode/default", "index/default",
                     "pretrain/default", "pretrain/vla", "sim-eval/default", "sim-eval-sweep/default",
                     "real-eval-queue/default", "finetune/default", "dagger-round/default"}
    sweep = next(d for d in spec["deployments"] if d["entrypoint"].endswith(":sim_eval_sweep"))
    assert sweep["schedules"][0]["interval"] > 0  # the sweep runs on a schedule
