"""Training settings are declared once (`abc_core.train.config`): the CLI options of `abc train | finetune | dagger`
and the `train` parameter of the pretrain, finetune and dagger-round flows are made from the dataclass, and each
recipe fills what a run leaves out."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from abc_core.train import DaggerConfig, FinetuneConfig, TrainConfig

ROOT = Path(__file__).resolve().parents[1]


def test_a_recipe_fills_what_a_flow_run_leaves_out_and_refuses_what_no_setting_is():
    from flows.dagger_round import dagger_round
    from flows.finetune import finetune
    from flows.pretrain import pretrain

    assert (FinetuneConfig().lr, DaggerConfig().lr) == (1e-5, 1e-5)
    assert FinetuneConfig().warmup_steps == TrainConfig().warmup_steps  # the rest of the recipe unchanged
    given = {"train": {"steps": 5, "batch_size": 4}}
    assert pretrain.validate_parameters(given)["train"] == TrainConfig(steps=5, batch_size=4)
    tuned = finetune.validate_parameters({"checkpoint": "run/step_0000001", **given})["train"]
    assert (tuned.steps, tuned.batch_size, tuned.lr) == (5, 4, 1e-5)
    assert dagger_round.validate_parameters(given)["train"].keep_best == 1
    with pytest.raises(Exception, match="stepz"):
        pretrain.validate_parameters({"train": {"stepz": 5}})
    with pytest.raises(Exception, match="steps 0: expected >= 1"):
        pretrain.validate_parameters({"train": {"steps": 0}})


def test_settings_left_at_none_come_from_the_model_presets_recipe():
    from abc_core.data.dataset import EpisodeRef
    from abc_core.models.policy import preset
    from abc_core.train import TrainJob

    paper, tiny = TrainConfig().for_preset("xL"), TrainConfig().for_preset("tiny")
    assert (paper.lr, paper.warmup_steps, paper.schedule, paper.freeze_text) == (1e-4, 1000, "constant", False)  # ABC's
    assert (tiny.lr, tiny.warmup_steps, tiny.schedule, tiny.freeze_text) == (1e-3, 100, "cosine", True)
    assert (tiny.batch_size, paper.batch_size) == (64, 32)
    assert TrainConfig(lr=3e-4).for_preset("tiny").lr == 3e-4  # what a run sets stays
    assert FinetuneConfig().for_preset("tiny").lr == 1e-5
    assert (tiny.start_weight, paper.start_weight, DaggerConfig().for_preset("tiny").start_weight) == (1.0, 0.0, 0.0)
    # the tiny recipe's vision stage: 3000 steps, at most a quarter of a run's; renders where the sim task is known
    long = TrainConfig(steps=10 ** 7, placement_task="bottles:bottles=1").for_preset("tiny")
    assert (long.vision_steps, long.placement_renders, long.placement_batch) == (3000, 10000, 32)
    assert (tiny.vision_steps, tiny.placement_renders) == (500, 0)  # 2000 steps, no task to render
    assert TrainConfig(steps=3, placement_task="bottles").for_preset("tiny").vision_steps == 0
    short = TrainConfig(steps=8, placement_task="bottles").for_preset("tiny")
    assert (short.vision_steps, short.placement_renders) == (2, 64)  # no more renders than its 2 batches of 32 draw
    assert (paper.vision_steps, paper.placement_renders) == (0, 0)
    for continued in (FinetuneConfig(), DaggerConfig()):  # a continuation keeps its parent's encoder
        assert (continued.for_preset("tiny").vision_steps, continued.for_preset("tiny").placement_renders) == (0, 0)
    small, large = preset("tiny"), preset("xL")  # the model's side of the recipe (README: learning)
    assert (small.conditioning, small.environment_input, small.environment_at, small.environment_target,
            small.action_space, small.chunk) == ("estimate", True, "start", "position_axis", "tool", 16)
    assert (small.vision.summary, small.vision.widths, small.aux_state_weight) == ("moments", (16, 32), 1.0)
    assert (large.conditioning, large.aux_state_weight, large.time_alpha) == ("xattn", 0.0, 1.0)
    assert (large.action_space, large.chunk, large.environment_input) == ("joint", 30, False)
    ref = EpisodeRef("cache/episode_0", "d", "0", 10, "task", "op")
    job = TrainJob("run", "runs/run", preset("S"), TrainConfig(steps=3), [ref], [], "norm_stats.json")
    assert (job.train.lr, job.train.steps) == (1e-4, 3)  # a job's settings are concrete, as its job.json records
    assert TrainJob.from_json(json.loads(json.dumps(job.to_json()))).train == job.train


PROBE = """
import json
import typer
from typer.testing import CliRunner
from prefect.utilities.callables import parameter_schema
from abc_cli.main import app
from abc_cli.settings import config_options
from abc_core.train import TrainConfig
from flows.dagger_round import dagger_round
from flows.finetune import finetune
from flows.pretrain import pretrain

found = {}
for command in ("train", "finetune", "dagger"):
    found["abc " + command] = CliRunner().invoke(app, [command, "--help"], terminal_width=240).output
probe = typer.Typer()

@probe.command()
@config_options(TrainConfig)
def show(train: TrainConfig = TrainConfig()) -> None:
    print("knob", train.throwaway_knob)

found["given"] = CliRunner().invoke(probe, ["--throwaway-knob", "5"]).output
for flow in (pretrain, finetune, dagger_round):
    schema = parameter_schema(flow.fn).model_dump()
    config = schema["properties"]["train"]["$ref"].rsplit("/", 1)[-1]
    given = {"train": {"throwaway_knob": 3}} | ({"checkpoint": "r/step_0000001"} if flow is finetune else {})
    found["flow " + flow.name] = {"schema": schema["definitions"][config]["properties"].get("throwaway_knob"),
                                  "default": schema["properties"]["train"]["default"].get("throwaway_knob"),
                                  "validated": flow.validate_parameters(given)["train"].throwaway_knob}
print(json.dumps(found))
"""


def test_a_new_setting_appears_in_every_training_command_and_flow(tmp_path):
    """Add a field to a copy of the code: `abc train`, `abc finetune`, `abc dagger` and the three flows take it."""
    tree = tmp_path / "tree"
    for package in ("abc_core", "abc_cli", "catalog", "tasks", "flows"):
        shutil.copytree(ROOT / package, tree / package, ignore=shutil.ignore_patterns("__pycache__"))
    config = tree / "abc_core" / "train" / "config.py"
    anchor = "    seed: int = setting("
    assert anchor in config.read_text()
    config.write_text(config.read_text().replace(
        anchor, '    throwaway_knob: int = setting(7, "a knob that exists only in this test")\n' + anchor))
    env = {**os.environ, "ABC_HOME": str(tmp_path / "home"), "COLUMNS": "240", "PYTHONPATH": str(tree)}
    out = subprocess.run([sys.executable, "-c", PROBE], cwd=tree, env=env, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    found = json.loads(out.stdout.strip().splitlines()[-1])
    for command in ("abc train", "abc finetune", "abc dagger"):
        assert "--throwaway-knob" in found[command] and "a knob that exists only in this test" in found[command]
    assert found["given"].strip() == "knob 5"
    for flow in ("flow pretrain", "flow finetune", "flow dagger-round"):
        assert found[flow]["schema"]["type"] == "integer" and found[flow]["default"] == 7, found[flow]
        assert found[flow]["validated"] == 3


def test_cli_options_carry_every_kind_of_setting_and_refuse_bad_values():
    import typer
    from typer.testing import CliRunner

    from abc_cli.settings import config_options

    probe = typer.Typer()

    @probe.command()
    @config_options(FinetuneConfig)
    def show(train: FinetuneConfig = FinetuneConfig()) -> None:
        print(type(train).__name__, train.lr, train.augment, train.compile, train.betas, train.cpu_budget_s)

    runner = CliRunner()
    assert runner.invoke(probe, []).output.split() == ["FinetuneConfig", "1e-05", "True", "False", "(0.9,", "0.95)",
                                                      "None"]
    given = runner.invoke(probe, ["--no-augment", "--compile", "--betas", "0.8", "0.9", "--cpu-budget-s", "5"])
    assert given.output.split()[2:] == ["False", "True", "(0.8,", "0.9)", "5.0"]
    refused = runner.invoke(probe, ["--cpu-budget-s", "-1"])
    assert refused.exit_code == 2 and "cpu_budget_s -1.0: expected a positive number of seconds" in refused.output
