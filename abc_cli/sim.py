"""`abc sim`: demonstrations from the scripted experts, and a look at a rollout."""

from __future__ import annotations

from pathlib import Path

import typer

from abc_cli.output import console
from abc_core.sim import DEMO_SEED
from abc_core.workspace import Workspace

app = typer.Typer(help=__doc__, no_args_is_help=True, add_completion=False)

TASK_OPT = typer.Option("bottles", "--task", help="sim task: bottles, mugs, dishrack, chess, spell, handover, sweep,"
                                                   " markers_drawer, hang_mug or pour_beads")
OPTION_OPT = typer.Option([], "--option", "-o", help="task option KEY=VALUE, e.g. -o bottles=1")
SIZE_OPT = typer.Option(224, "--image-size", help="square camera images (pixels)")
PROFILE_OPT = typer.Option("fast", "--profile", help="render profile: fast or quality")


def task_options(pairs: list[str]) -> dict:
    options = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise typer.BadParameter(f"{pair!r}: expected KEY=VALUE", param_hint="--option")
        options[key] = int(value) if value.lstrip("-").isdigit() else value
    return options


def _checked(task: str, options: dict) -> str:
    """The task's catalog category, once the task, its options and its expert are known good."""
    from abc_core.sim.experts import EXPERTS
    from abc_core.sim.tasks import make_task

    try:
        category = make_task(task, **options).category
    except (TypeError, ValueError) as e:
        raise typer.BadParameter(str(e), param_hint="--task/--option") from e
    if task not in EXPERTS:
        raise typer.BadParameter(f"no scripted expert for {task!r}", param_hint="--task")
    return category


@app.command("demo-data")
def demo_data(task: str = TASK_OPT, episodes: int = typer.Option(50, "--episodes", "-n"),
              operators: int = typer.Option(3, "--operators", help="operator styles, taken in turn"),
              out: Path | None = typer.Option(None, "--out", help="default: $ABC_HOME/data/sim/<task>"),
              seed: int = typer.Option(DEMO_SEED, "--seed", help="first episode's seed"),
              workers: int | None = typer.Option(None, "--workers", "-j", help="processes (default: all cores)"),
              option: list[str] = OPTION_OPT, image_size: int = SIZE_OPT, profile: str = PROFILE_OPT) -> None:
    """Record expert demonstrations in the recorder format; then `abc prepare-data DIR` catalogs them."""
    from abc_core.sim.demos import generate

    options = task_options(option)
    category = _checked(task, options)
    out = out or Workspace.from_env().create().data_dir / "sim" / task
    folders = generate(task, episodes, out, operators=operators, seed=seed, workers=workers,
                       image_size=image_size, render_profile=profile, task_options=options)
    console.print(f"{len(folders)} episodes in {out}\n"
                  f"next: abc prepare-data {out} --dataset sim-{task} --category {category}")


@app.command()
def render(task: str = TASK_OPT, seed: int = typer.Option(0, "--seed"),
           out: Path = typer.Option(Path("rollout.mp4"), "--out"),
           style: str = typer.Option("careful", "--style", help="operator style: careful, fast or sloppy"),
           strip: Path | None = typer.Option(None, "--strip", help="also a PNG strip of six moments"),
           option: list[str] = OPTION_OPT, image_size: int = SIZE_OPT, profile: str = PROFILE_OPT) -> None:
    """Render the expert's rollout: the three views side by side with the score, as an MP4."""
    from abc_core.sim.demos import render_rollout

    options = task_options(option)
    _checked(task, options)
    info = render_rollout(task, seed, out, style, image_size, profile, strip, **options)
    r = info.rubric
    console.print(f"{out}: {info.step} steps ({info.time_s:.1f} s), score {r.score}/{r.max_score}, "
                  f"strict success {r.strict_success}")
