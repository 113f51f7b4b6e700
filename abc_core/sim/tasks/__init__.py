"""Simulated evaluation tasks, by name. Each adds its objects to the station, randomizes them from a seed and
scores a state with its rubric."""

from __future__ import annotations

from abc_core.sim.tasks.base import Rubric, SimTask
from abc_core.sim.tasks.bottles import Bottles
from abc_core.sim.tasks.chess import Chess
from abc_core.sim.tasks.dishrack import Dishrack
from abc_core.sim.tasks.handover import Handover
from abc_core.sim.tasks.hang_mug import HangMug
from abc_core.sim.tasks.markers_drawer import MarkersDrawer
from abc_core.sim.tasks.mugs import Mugs
from abc_core.sim.tasks.pour_beads import PourBeads
from abc_core.sim.tasks.spell import Spell
from abc_core.sim.tasks.sweep import Sweep

TASKS: dict[str, type[SimTask]] = {"bottles": Bottles, "mugs": Mugs, "dishrack": Dishrack, "chess": Chess,
                                   "spell": Spell, "handover": Handover, "sweep": Sweep,
                                   "markers_drawer": MarkersDrawer, "hang_mug": HangMug,
                                   "pour_beads": PourBeads}


def make_task(name: str, **options) -> SimTask:
    if name not in TASKS:
        raise ValueError(f"unknown sim task {name!r}; available: {', '.join(TASKS)}")
    return TASKS[name](**options)


def parse_task(spec: str) -> tuple[str, dict]:
    """"bottles" or "bottles:bottles=1,other=x" -> (name, options): how evaluations name task variants."""
    name, _, rest = spec.partition(":")
    options = {}
    for pair in filter(None, rest.split(",")):
        key, sep, value = pair.partition("=")
        if not sep:
            raise ValueError(f"task {spec!r}: expected name:key=value,...")
        options[key] = int(value) if value.lstrip("-").isdigit() else value
    return name, options


__all__ = ["TASKS", "Rubric", "SimTask", "make_task", "parse_task"]
