"""Episodes as a Rerun recording (`rerun-sdk`, the `view` extra): what a curator looks at to judge an episode.
Per episode, under `<dataset>/<episode id>/`, on the `step` timeline (and `time`, seconds at 30 Hz):

    cameras/top, cameras/left, cameras/right    the cache's frames (JPEG-compressed)
    state/<joint>, action/<joint>               the 14 joint states and targets
    kept                                        1 inside the windows training reads, 0 in a cut
    intervention                                1 where an operator or the expert had control (DAgger data)
    subtask                                     a log line where each subtask segment starts
    quality                                     the episode's quality numbers and flags (static)
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from abc_core import layout
from abc_core.video.cache import CacheEpisode


@dataclass(frozen=True)
class ViewEpisode:
    cache_uri: str
    dataset: str
    episode_id: str
    prompt: str = ""
    subtasks: tuple[tuple[int, int, str], ...] = ()
    cuts: tuple[tuple[int, int], ...] = ()
    interventions: np.ndarray | None = None
    quality: dict = field(default_factory=dict)


def write_recording(episodes: Iterable[ViewEpisode], path: Path | None = None, spawn: bool = False,
                    jpeg_quality: int = 85) -> None:
    """Log the episodes into one recording, saved to `path` (.rrd) and/or shown in a spawned viewer."""
    import rerun as rr

    rec = rr.RecordingStream("abc-episodes")
    if spawn:
        rec.spawn()
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        rec.save(path)
    for ep in episodes:
        _log_episode(rr, rec, ep, jpeg_quality)
    rec.flush()
    if path is not None:
        rec.disconnect()


def _log_episode(rr, rec, ep: ViewEpisode, jpeg_quality: int) -> None:
    root = f"{ep.dataset}/{ep.episode_id}"
    cache = CacheEpisode(ep.cache_uri)
    values = cache.states_actions()
    n = len(values)
    steps = np.arange(n)
    index = [rr.TimeColumn("step", sequence=steps), rr.TimeColumn("time", duration=steps / layout.FPS)]
    for kind, block in (("state", values[:, : layout.DIM]), ("action", values[:, layout.DIM:])):
        for j, joint in enumerate(layout.JOINT_NAMES):
            rec.send_columns(f"{root}/{kind}/{joint}", indexes=index, columns=rr.Scalars.columns(scalars=block[:, j]))
    kept = np.ones(n)
    for start, end in ep.cuts:
        kept[start:end] = 0
    rec.send_columns(f"{root}/kept", indexes=index, columns=rr.Scalars.columns(scalars=kept))
    if ep.interventions is not None:
        rec.send_columns(f"{root}/intervention", indexes=index,
                         columns=rr.Scalars.columns(scalars=np.asarray(ep.interventions, np.float64)[:n]))
    rec.log(f"{root}/quality", rr.TextDocument(json.dumps({"prompt": ep.prompt, **ep.quality}, indent=1,
                                                          default=str)), static=True)
    for start, end, label in ep.subtasks:
        rec.set_time("step", sequence=start)
        rec.log(f"{root}/subtask", rr.TextLog(f"{label} [{start}, {end})"))
    for t, stacked in enumerate(cache.frames()):
        rec.set_time("step", sequence=t)
        rec.set_time("time", duration=t / layout.FPS)
        for role, view in zip(layout.CAMERA_ROLES, np.split(stacked, len(layout.CAMERA_ROLES), axis=0), strict=True):
            rec.log(f"{root}/cameras/{role}", rr.Image(view).compress(jpeg_quality=jpeg_quality))
