"""Scripted demonstrators, one per task: generators of (action14, subtask label) that drive both arms through
mink IK the way a teleoperator would, in one of several operator styles."""

from __future__ import annotations

from collections.abc import Callable, Iterator

from abc_core.sim.experts import (
    bottles,
    chess,
    dishrack,
    handover,
    hang_mug,
    markers_drawer,
    mugs,
    pour_beads,
    spell,
    sweep,
)
from abc_core.sim.experts.base import STYLES, Driver, Step, Style, style

EXPERTS: dict[str, Callable[..., Iterator[Step]]] = {
    "bottles": bottles.demonstrate, "mugs": mugs.demonstrate, "dishrack": dishrack.demonstrate,
    "chess": chess.demonstrate, "spell": spell.demonstrate, "handover": handover.demonstrate,
    "sweep": sweep.demonstrate, "markers_drawer": markers_drawer.demonstrate,
    "hang_mug": hang_mug.demonstrate, "pour_beads": pour_beads.demonstrate}


def expert_for(task: str) -> Callable[..., Iterator[Step]]:
    if task not in EXPERTS:
        raise ValueError(f"no scripted expert for sim task {task!r}; available: {', '.join(EXPERTS)}")
    return EXPERTS[task]


__all__ = ["EXPERTS", "STYLES", "Driver", "Step", "Style", "expert_for", "style"]
