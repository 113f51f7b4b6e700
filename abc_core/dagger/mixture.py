"""DAgger's 80:10:10 mixture: the data the policy was trained on, this round's intervention segments, and the
rest of this round's steps, as episode windows the training mixture samples by weight."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from abc_core.data.dataset import EpisodeRef
from abc_core.data.idle import runs

WEIGHTS = {"previous": 0.8, "interventions": 0.1, "rest": 0.1}


def round_parts(previous: list[EpisodeRef], round_refs: list[EpisodeRef], flags: dict[str, np.ndarray],
                previous_mixture: dict[str, float] | None = None,
                discarded: dict[str, list[list[int]]] | None = None) -> tuple[list[EpisodeRef], dict[str, float]]:
    """The three parts as one list of windows (`part` names each one's part) and the weights of the parts that
    have any steps (renormalized when one is empty, e.g. a round without interventions). `previous_mixture`: how
    the policy's own training drew its parts (by `EpisodeRef.mixture_part`); the previous data's 80 % keeps that
    split, so an earlier round's intervention segments keep their upweighting. Without it, or with one part, the
    previous data is one part. `discarded`: per episode, [start, stop) spans an operator marked (a botched
    intervention): recorded, but in neither part."""
    if previous_mixture and len(previous_mixture) > 1:
        parts = [replace(r, part=f"previous/{r.mixture_part}") for r in previous]
        total = sum(previous_mixture.values())
        earlier = {f"previous/{k}": WEIGHTS["previous"] * v / total for k, v in previous_mixture.items()}
    else:
        parts = [replace(r, part="previous") for r in previous]
        earlier = {"previous": WEIGHTS["previous"]}
    for ref in round_refs:  # each run of flags, clipped to the window the catalog keeps (an edit's cuts)
        episode_flags = np.asarray(flags[ref.episode_id], bool)
        kept = np.ones(len(episode_flags), bool)
        for a, b in (discarded or {}).get(ref.episode_id, []):
            kept[a:b] = False
        lo, hi = ref.start, ref.num_steps if ref.stop is None else ref.stop
        for part, steps in (("interventions", episode_flags & kept), ("rest", ~episode_flags & kept)):
            parts += [replace(ref, part=part, start=max(a, lo), stop=min(b, hi))
                      for a, b in runs(steps, True) if max(a, lo) < min(b, hi)]
    present = {p.part for p in parts}
    weights = {k: v for k, v in (earlier | {k: WEIGHTS[k] for k in ("interventions", "rest")}).items()
               if k in present}
    total = sum(weights.values())
    return parts, {k: v / total for k, v in weights.items()}
