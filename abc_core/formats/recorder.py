"""Our recorder format, written by the simulator, the demo generator and the DAgger recorder.

One folder per episode, plain files any tool can open:

    <root>/[<task>/]episode_<id>/
        episode.json        id, task, prompt, operator, collected_at, fps (30), t0_ns, cameras, subtasks, extra
        states.npy          float64 (T, 14): left arm 6 joints (rad), left gripper [0, 1], right arm 6, right gripper
        actions.npy         float64 (T, 14): absolute joint targets, same layout
        top.mp4 left.mp4 right.mp4   one H.264 frame per step, 30 fps, in step order
        interventions.npy   optional bool (T,): True where a teleoperator was in control (DAgger)
        environment_state.npy  optional float64 (T, E): privileged world state, in simulation the objects' poses
        step_times.npy      optional float64 (T,): when each step's command was sent, in seconds from the first
                            (a deployment's real clock; the fixed 30 Hz clock is the data's time base regardless)
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from datetime import datetime
from pathlib import Path

import av
import numpy as np

from abc_core import layout
from abc_core.episode import (
    FOLDER_GLOB,
    Episode,
    EpisodeError,
    Frames,
    Subtask,
    check_id,
    episode_folder,
    episode_id_of,
    episode_name,
)
from abc_core.formats.source import source_path, source_uri, unreadable
from abc_core.video.decode import count_video_frames, iter_video
from abc_core.video.encode import EncoderSettings, VideoWriter

FORMAT = "abc-recorder"
VERSION = 1
INTERVENTIONS = "interventions.npy"  #: the optional per-step flags of who had control


def interventions(folder: Path) -> np.ndarray | None:
    """An episode folder's per-step intervention flags (True where a teleoperator had control), or None where it
    recorded none."""
    found = Path(folder) / INTERVENTIONS
    return np.load(found).astype(bool) if found.is_file() else None


def detect(path: Path) -> bool:
    path = Path(path)
    return (path / "episode.json").is_file() or any(path.glob(f"{FOLDER_GLOB}/episode.json")) or any(
        path.glob(f"*/{FOLDER_GLOB}/episode.json"))


def discover(path: Path, **options: object) -> list[str]:
    path = Path(path)
    if (path / "episode.json").is_file():
        return [source_uri(path)]
    found = [*path.glob(f"{FOLDER_GLOB}/episode.json"), *path.glob(f"*/{FOLDER_GLOB}/episode.json")]
    folders = sorted({p.parent for p in found})
    return [source_uri(p) for p in folders]


def guess_id(uri: str) -> str:
    return episode_id_of(source_path(uri)[0].name)


def read(uri: str, **options: object) -> Episode:
    folder, _ = source_path(uri)
    name = folder.name
    meta_path = folder / "episode.json"
    try:
        meta = json.loads(meta_path.read_text())
    except FileNotFoundError as e:
        raise EpisodeError(name, "missing episode.json", meta_path) from e
    except json.JSONDecodeError as e:
        raise EpisodeError(name, f"episode.json is not valid JSON ({e})", meta_path) from e
    name = episode_name(meta.get("episode_id", guess_id(uri)) if isinstance(meta, dict) else guess_id(uri))
    try:
        return _episode(folder, meta, name, uri)
    except av.FFmpegError as e:  # first: PyAV's errors are ValueErrors too
        raise EpisodeError(name, f"cannot decode a camera video: {e}", folder) from e
    except KeyError as e:
        raise EpisodeError(name, f"episode.json has no {e.args[0]!r}", meta_path) from e
    except (ValueError, TypeError, AttributeError) as e:  # a bad date, a step that is not a number, a list for a dict
        raise EpisodeError(name, f"episode.json: {type(e).__name__}: {e}", meta_path) from e


def _episode(folder: Path, meta: dict, name: str, uri: str) -> Episode:
    meta_path = folder / "episode.json"
    if meta.get("fps", layout.FPS) != layout.FPS:
        raise EpisodeError(name, f"fps {meta['fps']}, expected {layout.FPS}", meta_path)

    def load(file: str) -> np.ndarray:
        if problem := unreadable(folder / file, file):
            raise EpisodeError(name, problem, folder / file)
        try:
            return np.load(folder / file).astype(np.float64)
        except (OSError, ValueError) as e:
            raise EpisodeError(name, f"cannot read {file}: {e}", folder / file) from e

    states, actions = load("states.npy"), load("actions.npy")
    cameras = meta.get("cameras", {r: f"{r}.mp4" for r in layout.CAMERA_ROLES})
    resolutions: dict[str, tuple[int, int]] = {}
    for role in layout.CAMERA_ROLES:
        if role not in cameras:
            continue
        if not isinstance(cameras[role], str) or Path(cameras[role]).name != cameras[role]:
            raise EpisodeError(name, f"camera {role}: file {ascii(cameras[role])}, expected a file name in the "
                                     "episode folder", meta_path)
        video = folder / cameras[role]
        if problem := unreadable(video, f"video file {cameras[role]} for camera {role}"):
            raise EpisodeError(name, problem, video)
        n = count_video_frames(video)
        if n != len(states):
            raise EpisodeError(name, f"{n} video frames in {cameras[role]}, {len(states)} state rows", video)
        known = meta.get("camera_resolutions", {}).get(role)
        resolutions[role] = tuple(known) if known else _probe_size(video)

    def frames() -> Iterator[Frames]:
        streams = {r: iter_video(folder / cameras[r]) for r in resolutions}
        for step in zip(*streams.values(), strict=True):
            yield dict(zip(streams, step, strict=True))

    extra = dict(meta.get("extra", {}))
    if (flags := interventions(folder)) is not None:
        extra["interventions"] = flags
    environment = load("environment_state.npy") if (folder / "environment_state.npy").is_file() else None
    return Episode(
        episode_id=str(meta["episode_id"]), task=meta["task"], prompt=meta.get("prompt") or meta["task"],
        states=states, actions=actions, frames=frames, camera_resolutions=resolutions,
        source_uri=uri, source_format="recorder", operator_id=meta.get("operator_id"),
        collected_at=datetime.fromisoformat(meta["collected_at"]) if meta.get("collected_at") else None,
        subtasks=[Subtask(int(s["start_step"]), int(s["end_step"]), s["label"]) for s in meta.get("subtasks", [])],
        t0_ns=int(meta.get("t0_ns", 0)), extra=extra, environment_state=environment,
    ).validate()


def _probe_size(video: Path) -> tuple[int, int]:
    with av.open(str(video)) as c:
        s = c.streams.video[0]
        return s.width, s.height


ENCODER = EncoderSettings(crf=20, threads=1)  #: each camera's MP4, as the recorder writes it


class EpisodeRecorder:
    """Streams one episode to `root/<task>/episode_<id>`: `add` a step at a time (the camera frames, state and
    action of that step), then `finish` with the metadata. Everything goes to a temp folder that is renamed into
    place at the end, so a crash leaves no half episode; `abort` (or leaving a `with` block on an error) cleans up."""

    def __init__(self, root: Path, episode_id: str, task: str,
                 encoder: EncoderSettings = ENCODER):
        self.episode_id, self.task = episode_id, task
        self.final = episode_folder(Path(root) / check_id("task folder", task), episode_id)
        self.final.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{self.final.name}-", dir=self.final.parent))
        self._writers = {r: VideoWriter(self.tmp / f"{r}.mp4", encoder) for r in layout.CAMERA_ROLES}
        self._sizes: dict[str, list[int]] = {}
        self.states: list[np.ndarray] = []
        self.actions: list[np.ndarray] = []
        self.interventions: list[bool] = []
        self.environment: list[np.ndarray] = []
        self.times: list[float] = []

    def __len__(self) -> int:
        return len(self.states)

    def add(self, frames: Frames, state: np.ndarray, action: np.ndarray, intervention: bool = False,
            environment_state: np.ndarray | None = None, time_s: float | None = None) -> None:
        for role, writer in self._writers.items():
            writer.write(frames[role])
            self._sizes.setdefault(role, [frames[role].shape[1], frames[role].shape[0]])
        self.states.append(np.asarray(state, dtype=np.float64))
        self.actions.append(np.asarray(action, dtype=np.float64))
        self.interventions.append(bool(intervention))
        if environment_state is not None:
            self.environment.append(np.asarray(environment_state, dtype=np.float64))
        if time_s is not None:
            self.times.append(float(time_s))

    def finish(self, *, prompt: str | None = None, operator_id: str | None = None,
               collected_at: datetime | None = None, subtasks: Iterable[Subtask] = (), t0_ns: int = 0,
               with_interventions: bool = False, extra: dict | None = None) -> Path:
        counts = {r: w.close() for r, w in self._writers.items()}
        if any(n != len(self) for n in counts.values()):
            raise ValueError(f"{episode_name(self.episode_id)}: video frames {counts}, {len(self)} state rows")
        np.save(self.tmp / "states.npy", np.stack(self.states))
        np.save(self.tmp / "actions.npy", np.stack(self.actions))
        if with_interventions:
            np.save(self.tmp / INTERVENTIONS, np.array(self.interventions, dtype=bool))
        if self.environment:
            if len(self.environment) != len(self):
                raise ValueError(f"{episode_name(self.episode_id)}: environment state at {len(self.environment)} "
                                 f"of {len(self)} steps, expected every step or none")
            np.save(self.tmp / "environment_state.npy", np.stack(self.environment))
        if self.times:
            if len(self.times) != len(self):
                raise ValueError(f"{episode_name(self.episode_id)}: step times at {len(self.times)} of {len(self)} "
                                 f"steps, expected every step or none")
            np.save(self.tmp / "step_times.npy", np.array(self.times))
        meta = {
            "format": FORMAT, "version": VERSION, "episode_id": self.episode_id, "task": self.task,
            "prompt": prompt or self.task, "operator_id": operator_id,
            "collected_at": collected_at.isoformat() if collected_at else None,
            "fps": layout.FPS, "t0_ns": t0_ns, "num_steps": len(self),
            "joint_names": list(layout.JOINT_NAMES),
            "cameras": {r: f"{r}.mp4" for r in layout.CAMERA_ROLES},
            "camera_resolutions": self._sizes,
            "subtasks": [{"start_step": s.start_step, "end_step": s.end_step, "label": s.label} for s in subtasks],
            "extra": extra or {},
        }
        (self.tmp / "episode.json").write_text(json.dumps(meta, indent=2))
        if self.final.exists():
            shutil.rmtree(self.final)
        os.rename(self.tmp, self.final)
        return self.final

    def abort(self) -> None:
        for writer in self._writers.values():
            writer.__exit__(RuntimeError, None, None)
        shutil.rmtree(self.tmp, ignore_errors=True)

    def __enter__(self) -> EpisodeRecorder:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()


def write_episode(
    root: Path,
    *,
    episode_id: str,
    task: str,
    states: np.ndarray,
    actions: np.ndarray,
    frames: Iterable[Frames],
    interventions: np.ndarray | None = None,
    environment_state: np.ndarray | None = None,
    encoder: EncoderSettings = ENCODER,
    **meta,
) -> Path:
    """Write one whole episode folder `root/<task>/episode_<id>` atomically (see `EpisodeRecorder`)."""
    flags = np.zeros(len(states), bool) if interventions is None else np.asarray(interventions, bool)
    with EpisodeRecorder(root, episode_id, task, encoder) as recorder:
        count = 0
        for count, frame in enumerate(frames, 1):
            if count <= len(states):
                recorder.add(frame, states[count - 1], actions[count - 1], flags[count - 1],
                             None if environment_state is None else environment_state[count - 1])
        if count != len(states):
            raise ValueError(f"{episode_name(episode_id)}: {count} video frames, {len(states)} state rows")
        return recorder.finish(with_interventions=interventions is not None, **meta)
