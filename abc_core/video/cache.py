"""The ABC training cache: per dataset `norm_stats.json` and `<split>/episode_<id>/` holding `states_actions.bin`
(float64 (T, 28): 14 state then 14 action columns), the stacked camera MP4 and `episode_metadata.json`; ours
add `environment_state.bin` (float64 (T, E), E in the metadata) where the source recorded a privileged world
state (ABC's loaders never open it). Episodes are encoded into a local folder; a cache on S3 receives the
finished folder."""

from __future__ import annotations

import json
import os
import shutil
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from fractions import Fraction
from functools import cached_property
from pathlib import Path

import av
import numpy as np

from abc_core import layout
from abc_core.episode import Episode, EpisodeError
from abc_core.video.encode import EncoderSettings, VideoWriter
from abc_core.video.frame_index import FrameIndex
from abc_core.video.letterbox import letterbox
from abc_core.video.storage import join_uri, open_source, read_bytes, upload_folder

STATES_ACTIONS = "states_actions.bin"
VIDEO = "combined_camera-images-rgb.mp4"
METADATA = "episode_metadata.json"
ENVIRONMENT = "environment_state.bin"
NORM_STATS = "norm_stats.json"


@dataclass(frozen=True)
class CacheEpisode:
    """One episode folder of the cache: a local path or an s3:// prefix."""

    uri: str

    @property
    def name(self) -> str:
        return self.uri.rstrip("/").rsplit("/", 1)[-1]

    @property
    def video_uri(self) -> str:
        return join_uri(self.uri, VIDEO)

    @cached_property
    def metadata(self) -> dict:
        return json.loads(read_bytes(join_uri(self.uri, METADATA)))

    @property
    def num_steps(self) -> int:
        return int(self.metadata["num_steps"])

    @property
    def frame_index(self) -> FrameIndex:
        return FrameIndex(self.num_steps)

    def frames(self, format: str = "rgb24") -> Iterator[np.ndarray]:
        """The stacked video's frames in order, decoded whole (`format`: a PyAV pixel format, e.g. "gray")."""
        with open_source(self.video_uri) as source, av.open(source, format="mp4") as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            for frame in container.decode(stream):
                yield frame.to_ndarray(format=format)

    def states_actions(self) -> np.ndarray:
        data = np.frombuffer(read_bytes(join_uri(self.uri, STATES_ACTIONS)), dtype="<f8")
        if data.size % (2 * layout.DIM):
            raise EpisodeError(self.name, f"{STATES_ACTIONS} holds {data.size} values, not a multiple of "
                                          f"{2 * layout.DIM}", join_uri(self.uri, STATES_ACTIONS))
        return data.reshape(-1, 2 * layout.DIM)

    def environment_state(self) -> np.ndarray | None:
        """(T, E) privileged world state, or None where the episode has none."""
        dim = self.metadata.get("environment_dim")
        if not dim:
            return None
        data = np.frombuffer(read_bytes(join_uri(self.uri, ENVIRONMENT)), dtype="<f8")
        if data.size != self.num_steps * dim:
            raise EpisodeError(self.name, f"{ENVIRONMENT} holds {data.size} values, expected {self.num_steps} "
                                          f"steps × {dim}", join_uri(self.uri, ENVIRONMENT))
        return data.reshape(self.num_steps, dim)


def write_episode(
    episode: Episode, dest: Path, *, image_size: int = layout.IMAGE_SIZE,
    encoder: EncoderSettings = EncoderSettings(), extra_metadata: dict | None = None,
) -> Path:
    """Re-encode `episode` into the local cache folder `dest` (…/<split>/episode_<id>): written into a temporary
    folder beside it, verified packet by packet, then renamed into place, replacing an older version."""
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.parent / f".tmp-{dest.name}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        num_steps = episode.num_steps
        np.concatenate([episode.states, episode.actions], axis=1).astype("<f8").tofile(tmp / STATES_ACTIONS)
        if episode.environment_state is not None:
            episode.environment_state.astype("<f8").tofile(tmp / ENVIRONMENT)
        writer = VideoWriter(tmp / VIDEO, encoder)
        with writer:
            for step, frames in enumerate(episode.frames()):
                if step >= num_steps:
                    raise EpisodeError(episode.name, f"more than {num_steps} video frames, {num_steps} state rows",
                                       episode.source_uri)
                writer.write(np.concatenate([letterbox(frames[r], image_size) for r in layout.CAMERA_ROLES]))
        if writer.count != num_steps:
            raise EpisodeError(episode.name, f"{writer.count} video frames, {num_steps} state rows",
                               episode.source_uri)
        verify_cache_video(tmp / VIDEO, num_steps, episode.name)
        metadata = {
            "task_name": episode.task,
            "cameras": [layout.CACHE_CAMERA_NAMES[r] for r in layout.CAMERA_ROLES],
            "camera_resolutions": {layout.CACHE_CAMERA_NAMES[r]: list(episode.camera_resolutions[r])
                                   for r in layout.CAMERA_ROLES},
            "alignment": layout.ALIGNMENT,
            "t0_ns": int(episode.t0_ns),
            "tick_ns": layout.TICK_NS,
            "num_steps": num_steps,
            # our own keys
            "episode_id": episode.episode_id,
            "camera_roles": list(layout.CAMERA_ROLES),
            "image_size": image_size,
            "prompt": episode.prompt,
            "operator_id": episode.operator_id,
            "collected_at": episode.collected_at.isoformat() if episode.collected_at else None,
            "subtasks": [[s.start_step, s.end_step, s.label] for s in episode.subtasks],
            "source": episode.source_uri,
            "source_format": episode.source_format,
            "environment_dim": 0 if episode.environment_state is None else int(episode.environment_state.shape[1]),
            **(extra_metadata or {}),
        }
        (tmp / METADATA).write_text(json.dumps(metadata, indent=2))
        _replace_dir(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dest


def folder_bytes(folder: Path) -> int:
    return sum(f.stat().st_size for f in Path(folder).iterdir())


def publish(local: Path, prefix_uri: str, *, client=None) -> str:
    """Upload a finished local episode folder to `prefix_uri` (metadata last, so it marks a complete episode);
    the local copy is removed, whether the upload succeeded or failed; returns the episode's URI."""
    try:
        upload_folder(local, prefix_uri, last=METADATA, client=client)
    finally:  # uploaded, or failed for good: the local copy goes either way (a rerun encodes the episode again)
        shutil.rmtree(local, ignore_errors=True)
    return prefix_uri


def _replace_dir(src: Path, dest: Path) -> None:
    if dest.exists():
        old = dest.parent / f".old-{dest.name}-{uuid.uuid4().hex[:8]}"
        os.rename(dest, old)
        os.rename(src, dest)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(src, dest)


def verify_cache_video(uri: str | Path, num_steps: int, episode: str, *, client=None) -> None:
    """Read the packets of a cache MP4 and raise `EpisodeError` unless it has the ABC layout exactly:
    `num_steps` frames, pts = 512·k in time base 1/15360, keyframes at k % 30 == 0 and nowhere else,
    decode order == presentation order (no B-frames), and the moov atom ahead of the media data."""
    path = str(uri)
    source = open_source(uri, client=client)
    try:
        container = av.open(source, format="mp4")
    except av.FFmpegError as e:
        source.close()
        raise EpisodeError(episode, f"cannot open video: {e}", path) from e
    with source, container:
        if not container.streams.video:
            raise EpisodeError(episode, "no video stream", path)
        stream = container.streams.video[0]
        if stream.time_base != Fraction(1, layout.MP4_TIME_BASE):
            raise EpisodeError(episode, f"time base {stream.time_base}, expected 1/{layout.MP4_TIME_BASE}", path)
        if stream.codec_context.name != "h264":
            raise EpisodeError(episode, f"codec {stream.codec_context.name}, expected h264", path)
        k = -1
        for k, packet in enumerate(p for p in container.demux(stream) if p.size):
            expected = k * layout.PTS_PER_FRAME
            if packet.pts != expected or packet.dts != packet.pts:
                raise EpisodeError(
                    episode, f"frame {k}: pts {packet.pts} dts {packet.dts}, expected both {expected} "
                    "(constant 30 fps, no B-frames)", path)
            if packet.is_keyframe != (k % layout.GOP == 0):
                what = "a keyframe" if packet.is_keyframe else "not a keyframe"
                raise EpisodeError(episode, f"frame {k} is {what}; expected keyframes exactly every "
                                            f"{layout.GOP} frames", path)
        if k + 1 != num_steps:
            raise EpisodeError(episode, f"{k + 1} video frames, {num_steps} state rows", path)
        source.seek(0)
        head = source.read(64 * 1024)
    moov, mdat = head.find(b"moov"), head.find(b"mdat")
    if moov < 0 or (0 <= mdat < moov):
        raise EpisodeError(episode, "moov atom is not at the front (expected +faststart)", path)
