"""Idle heads and tails: the steps before the operator starts moving and after they stop, found from the
commanded actions (absolute joint targets and grippers), so they can be cut from what training reads; and the
runs of a per-step flag (DAgger's interventions, a camera's repeated frames)."""

from __future__ import annotations

import numpy as np


def active_window(actions: np.ndarray, tolerance: float = 0.01, margin: int = 5) -> tuple[int, int]:
    """Steps [start, stop) from the first action that differs from the first by more than `tolerance` (rad, or
    gripper fraction) in any dimension to the last that differs from the last, widened by `margin` steps each
    way. An episode that never moves is all idle: (0, 0)."""
    actions = np.asarray(actions, dtype=np.float64)
    if len(actions) == 0:
        return 0, 0
    moved_from_start = np.flatnonzero(np.abs(actions - actions[0]).max(axis=1) > tolerance)
    moved_from_end = np.flatnonzero(np.abs(actions - actions[-1]).max(axis=1) > tolerance)
    if len(moved_from_start) == 0:
        return 0, 0
    start = max(0, int(moved_from_start[0]) - margin)
    # it moves away from its start; if every step is still near the last one, the motion ends where it starts
    last = int(moved_from_end[-1]) if len(moved_from_end) else int(moved_from_start[-1])
    stop = min(len(actions), max(last + 1 + margin, start + 1))
    return start, stop


def runs(flags: np.ndarray, value: bool) -> list[tuple[int, int]]:
    """[start, stop) of each run of `value` in a boolean array."""
    padded = np.r_[False, np.asarray(flags, bool) == value, False]
    edges = np.flatnonzero(np.diff(padded.astype(np.int8)))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))
