"""The label vocabularies a policy is conditioned on: the operator ids and subtask labels of the episodes it was
trained on, with the steps each covers. A checkpoint keeps them (`config.json`'s "labels"), so that at
deployment an operator or subtask it never saw is refused instead of silently meaning nothing."""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable

from abc_core.data.dataset import EpisodeRef


def label_vocabulary(episodes: Iterable[EpisodeRef], parent: dict | None = None) -> dict[str, dict[str, int]]:
    """{"operators": {id: steps}, "subtasks": {label: steps}} over the episodes' windows, added to a parent
    checkpoint's vocabulary (a finetuned policy still knows what its parent knew)."""
    operators, subtasks = Counter(), Counter()
    for kind, counts in (parent or {}).items():
        (operators if kind == "operators" else subtasks).update(counts)
    for e in episodes:
        stop = e.num_steps if e.stop is None else e.stop
        if e.operator_id:
            operators[e.operator_id] += e.steps
        for start, end, label in e.subtasks:
            subtasks[label] += max(0, min(end, stop) - max(start, e.start))
    return {"operators": dict(sorted(operators.items())), "subtasks": dict(sorted(subtasks.items()))}


def check_labels(labels: dict | None, operator: str = "", subtask: str = "", where: str = "the checkpoint") -> None:
    """Refuse an operator or subtask that `labels` (a checkpoint's vocabulary) does not hold; a checkpoint from
    before vocabularies were kept (None) takes any."""
    if labels is None:
        return
    for kind, value in (("operators", operator), ("subtasks", subtask)):
        known = labels.get(kind, {})
        if value and value not in known:
            raise ValueError(f"{kind[:-1]} {value!r} is not one {where} was trained with; it knows "
                             f"{', '.join(map(repr, known)) or 'none'}")
