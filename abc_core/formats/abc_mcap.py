"""ABC release episodes: one MCAP file per episode at `<root>/<task>/episode_<id>/episode.mcap`, protobuf messages,
asynchronous streams aligned causally to the 30 Hz clock (for each tick, the latest message at or before it)."""

from __future__ import annotations

import hashlib
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from abc_core import layout
from abc_core.episode import (
    FOLDER_GLOB,
    Episode,
    EpisodeError,
    Frames,
    episode_id_of,
    episode_name,
    is_episode_folder,
    subtasks_from_times,
)
from abc_core.formats.source import source_path, source_uri, unreadable
from abc_core.video.decode import H264Decoder

FILE_NAME = "episode.mcap"
ARM_TOPICS = ("/left-arm-{}", "/right-arm-{}")
EE_TOPICS = ("/left-ee-{}", "/right-ee-{}")
CAMERA_TOPICS = {"top": "/top-camera", "left": "/left-wrist-camera", "right": "/right-wrist-camera"}
STEREO_TOP = ("/top-left-camera", "/top-right-camera")
INSTRUCTION_TOPIC = "/instruction"
METADATA_NAME = "session-metadata"


def detect(path: Path) -> bool:
    path = Path(path)
    return (path.is_file() and path.suffix == ".mcap") or (path / FILE_NAME).is_file() or any(
        path.glob(f"{FOLDER_GLOB}/{FILE_NAME}")) or any(path.glob(f"*/{FOLDER_GLOB}/{FILE_NAME}"))


def discover(path: Path, **options: object) -> list[str]:
    path = Path(path)
    if path.is_file():
        return [source_uri(path)]
    if (path / FILE_NAME).is_file():
        return [source_uri(path / FILE_NAME)]
    files = {*path.glob(f"{FOLDER_GLOB}/{FILE_NAME}"), *path.glob(f"*/{FOLDER_GLOB}/{FILE_NAME}")}
    return [source_uri(p) for p in sorted(files)]


def guess_id(uri: str) -> str:
    path = source_path(uri)[0]
    return episode_id_of(path.parent.name if path.name == FILE_NAME else path.stem)


def top_eye(episode_id: str) -> str:
    """ABC's deterministic stereo choice: the left eye when byte 0 of sha1(episode id) is even."""
    return STEREO_TOP[0] if hashlib.sha1(episode_id.encode()).digest()[0] % 2 == 0 else STEREO_TOP[1]


@dataclass
class _Stream:
    times: list[int]
    values: list

    def select(self, ticks: np.ndarray) -> np.ndarray:
        """Index of the latest message at or before each tick."""
        t = np.maximum.accumulate(np.asarray(self.times, dtype=np.int64))
        return np.searchsorted(t, ticks, side="right") - 1


def _stamp(message, log_time: int) -> int:
    ts = getattr(message, "timestamp", None)
    ns = ts.seconds * 1_000_000_000 + ts.nanos if ts is not None else 0
    return ns or log_time


def read(uri: str, **options: object) -> Episode:
    path = source_path(uri)[0]
    name = episode_name(guess_id(uri))
    if problem := unreadable(path, "MCAP file"):
        raise EpisodeError(name, problem, path)
    if path.stat().st_size == 0:
        raise EpisodeError(name, "empty MCAP file (0 bytes)", path)
    streams: dict[str, _Stream] = {}
    metadata: dict[str, str] = {}
    first_frames: dict[str, bytes] = {}
    try:
        with open(path, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            for record in reader.iter_metadata():
                if record.name == METADATA_NAME:
                    metadata = dict(record.metadata)
            for _schema, channel, message, decoded in reader.iter_decoded_messages():
                s = streams.setdefault(channel.topic, _Stream([], []))
                s.times.append(_stamp(decoded, message.log_time))
                if hasattr(decoded, "position"):
                    s.values.append(list(decoded.position))
                elif hasattr(decoded, "format") and hasattr(decoded, "frame_id"):
                    first_frames.setdefault(channel.topic, decoded.data)
                    s.values.append(None)
                else:
                    s.values.append(getattr(decoded, "data", ""))
    except (McapError, EOFError, ValueError, OSError) as e:
        raise EpisodeError(name, f"not a readable MCAP file (truncated or corrupt?): {type(e).__name__}: {e}",
                           path) from e
    except Exception as e:  # the protobuf decoder raises its own types on corrupt payloads
        raise EpisodeError(name, f"cannot decode messages: {type(e).__name__}: {e}", path) from e

    episode_id = metadata.get("session-uuid") or guess_id(uri)
    name = episode_name(episode_id)
    cameras = dict(CAMERA_TOPICS)
    if cameras["top"] not in streams and any(t in streams for t in STEREO_TOP):
        eye = top_eye(episode_id)
        cameras["top"] = eye if eye in streams else next(t for t in STEREO_TOP if t in streams)
    required = [t.format(kind) for kind in ("state", "action") for t in (*ARM_TOPICS, *EE_TOPICS)]
    required += list(cameras.values())
    missing = [t for t in required if t not in streams or not streams[t].times]
    if missing:
        raise EpisodeError(name, f"missing topic(s) {missing}; expected {required}", path)

    start = max(streams[t].times[0] for t in required)
    end = min(max(streams[t].times) for t in required)
    ticks = layout.tick_times_ns(start, end)
    if len(ticks) == 0:
        raise EpisodeError(name, f"streams do not overlap on the 30 Hz clock (latest start {start} ns, "
                                 f"earliest end {end} ns)", path)

    def vector(kind: str) -> np.ndarray:
        cols = []
        for arm, ee in zip(ARM_TOPICS, EE_TOPICS, strict=True):
            for topic, width in ((arm.format(kind), layout.ARM_JOINTS), (ee.format(kind), 1)):
                s = streams[topic]
                rows = [s.values[i] for i in s.select(ticks)]
                bad = next((r for r in rows if len(r) != width), None)
                if bad is not None:
                    raise EpisodeError(name, f"{topic}: position has {len(bad)} values, expected {width}", path)
                cols.append(np.asarray(rows, dtype=np.float64).reshape(len(ticks), width))
        return np.concatenate(cols, axis=1)

    states, actions = vector("state"), vector("action")
    prompt = next((v for v in streams.get(INSTRUCTION_TOPIC, _Stream([], [])).values if v), "")
    task = path.parent.parent.name if is_episode_folder(path.parent.name) else path.parent.name
    resolutions = {role: _frame_size(first_frames[topic], name, topic, path) for role, topic in cameras.items()}
    selections = {role: streams[topic].select(ticks) for role, topic in cameras.items()}

    def frames() -> Iterator[Frames]:
        yield from _aligned_frames(path, cameras, selections, len(ticks), name)

    annotation_topics = sorted(t for t in streams if "annotation" in t.lower())
    spans = _annotation_spans([(t, v) for topic in annotation_topics
                               for t, v in zip(streams[topic].times, streams[topic].values, strict=True)],
                              int(ticks[-1]))
    return Episode(
        episode_id=episode_id, task=task, prompt=prompt or task.replace("_", " "), states=states, actions=actions,
        frames=frames, camera_resolutions=resolutions, source_uri=uri, source_format="abc-mcap",
        operator_id=metadata.get("operator-id") or metadata.get("operator") or None,
        collected_at=datetime.fromtimestamp(start / 1e9, tz=UTC),
        subtasks=subtasks_from_times(spans, int(ticks[0]), len(ticks)), t0_ns=int(ticks[0]),
        extra={"cameras": cameras, "metadata": metadata},
    ).validate()


def _annotation_spans(marks: list[tuple[int, str]], end_ns: int) -> list[tuple[int, int, str]]:
    """Each annotation opens a subtask labelled with its text, which lasts until the next annotation (an empty
    one just closes it) or the end of the episode."""
    marks = sorted(marks)
    spans = []
    for i, (t, label) in enumerate(marks):
        if label.strip():
            spans.append((t, (marks[i + 1][0] - 1) if i + 1 < len(marks) else end_ns, label.strip()))
    return spans


def _frame_size(access_unit: bytes, name: str, topic: str, path: Path) -> tuple[int, int]:
    decoder = H264Decoder()
    try:
        images = decoder.decode(access_unit) or decoder.flush()
    except Exception as e:
        raise EpisodeError(name, f"{topic}: first access unit is not decodable H.264 ({e})", path) from e
    if not images:
        raise EpisodeError(name, f"{topic}: first access unit decodes to no frame", path)
    h, w = images[0].shape[:2]
    return w, h


def _aligned_frames(path: Path, cameras: dict[str, str], selections: dict[str, np.ndarray], num_steps: int,
                    name: str) -> Iterator[Frames]:
    """One pass over the camera topics in log-time order: decode each camera's access units and hand out, per
    tick, the frame its selection names. A frame selected by several ticks is repeated; unselected ones dropped."""
    role_of = {topic: role for role, topic in cameras.items()}
    decoders = {role: H264Decoder() for role in cameras}
    decoded = dict.fromkeys(cameras, 0)
    next_tick = dict.fromkeys(cameras, 0)
    pending: dict[str, deque] = {role: deque() for role in cameras}
    emitted = 0

    def take(role: str, images: list[np.ndarray]) -> None:
        sel = selections[role]
        for image in images:
            j = decoded[role]
            decoded[role] += 1
            while next_tick[role] < num_steps and sel[next_tick[role]] == j:
                pending[role].append(image)
                next_tick[role] += 1

    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, channel, _message, video in reader.iter_decoded_messages(topics=list(role_of)):
            take(role_of[channel.topic], decoders[role_of[channel.topic]].decode(video.data))
            while emitted < num_steps and all(pending.values()):
                yield {role: pending[role].popleft() for role in cameras}
                emitted += 1
            if emitted == num_steps:
                return
    for role, decoder in decoders.items():
        take(role, decoder.flush())
    while emitted < num_steps and all(pending.values()):
        yield {role: pending[role].popleft() for role in cameras}
        emitted += 1
    if emitted < num_steps:
        short = {cameras[r]: decoded[r] for r in cameras}
        raise EpisodeError(name, f"video ends early: decoded frames per topic {short}, {num_steps} steps expected",
                           path)
