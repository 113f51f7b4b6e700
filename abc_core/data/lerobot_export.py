"""Writes catalog episodes out as a LeRobot dataset, codebase v3.0 (the layout `abc_core.formats.lerobot` reads):
the states, actions and camera frames of each episode window from the training cache, its prompt as the task.

    meta/info.json                                  features, fps, totals, path templates
    meta/stats.json                                 per-feature min, max, mean, std, count (images per channel)
    meta/tasks.parquet                              task strings (the index) and task_index
    meta/episodes/chunk-000/file-000.parquet        per episode: length, tasks, where its rows and video lie,
                                                    its stats, and where it came from (abc/dataset, abc/...)
    data/chunk-CCC/file-FFF.parquet                 observation.state, action (float32 lists of 14), timestamp,
                                                    frame_index, episode_index, index, task_index
    videos/<camera key>/chunk-CCC/file-FFF.mp4      the episodes of a file one after another

Each file holds up to `episodes_per_file` episodes; file indices run to `chunks_size` - 1, then the chunk index
moves on, as LeRobot numbers them. The cameras are the cache's (square, letterboxed); `fps` may be 30 or a
divisor of it (every k-th step). Written into a temporary folder, renamed into place when complete."""

from __future__ import annotations

import json
import shutil
import uuid
from collections.abc import Iterable
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from abc_core import layout
from abc_core.episode import EpisodeError
from abc_core.video.cache import CacheEpisode

DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
CAMERA_KEYS = {"top": "observation.images.cam_high", "left": "observation.images.cam_left_wrist",
               "right": "observation.images.cam_right_wrist"}
STATE, ACTION, ENVIRONMENT = "observation.state", "action", "observation.environment_state"
CODECS = {"h264": ("libx264", {"g": "2", "crf": "23", "preset": "fast", "bf": "0"}),
          "av1": ("libsvtav1", {"g": "2", "crf": "30", "preset": "12"})}


@dataclass(frozen=True)
class ExportEpisode:
    """One LeRobot episode: a window [start, stop) of a cache episode, and what it came from."""

    cache_uri: str
    dataset: str
    episode_id: str
    prompt: str
    operator_id: str | None
    start: int = 0
    stop: int | None = None


def _stats(values: np.ndarray) -> dict:
    v = values.astype(np.float64)
    return {"min": v.min(0).tolist(), "max": v.max(0).tolist(), "mean": v.mean(0).tolist(),
            "std": v.std(0).tolist(), "count": [len(v)]}


class _Moments:
    """Running per-channel image stats in [0, 1] (LeRobot's (3, 1, 1) shape)."""

    def __init__(self):
        self.n, self.sum, self.sq = 0, np.zeros(3), np.zeros(3)
        self.lo, self.hi = np.ones(3), np.zeros(3)

    def add(self, image: np.ndarray) -> None:
        v = image.reshape(-1, 3).astype(np.float64) / 255.0
        self.n += len(v)
        self.sum += v.sum(0)
        self.sq += (v ** 2).sum(0)
        self.lo, self.hi = np.minimum(self.lo, v.min(0)), np.maximum(self.hi, v.max(0))

    def stats(self, frames: int) -> dict:
        mean = self.sum / max(self.n, 1)
        std = np.sqrt(np.maximum(self.sq / max(self.n, 1) - mean ** 2, 0))
        return {k: x.reshape(3, 1, 1).tolist() for k, x in (("min", self.lo), ("max", self.hi), ("mean", mean),
                                                           ("std", std))} | {"count": [frames]}


def _vectors(rows: list[np.ndarray]) -> pa.Array:
    flat = pa.array(np.concatenate(rows).astype(np.float32).ravel(), type=pa.float32())
    return pa.FixedSizeListArray.from_arrays(flat, rows[0].shape[1])


def export_lerobot(episodes: Iterable[ExportEpisode], out: Path, *, fps: int = layout.FPS, codec: str = "h264",
                   episodes_per_file: int = 500, chunks_size: int = 1000, robot_type: str = "yam-bimanual",
                   progress=None) -> dict:
    """Write `episodes` as a LeRobot v3.0 dataset at `out` (which must not exist). Returns its totals."""
    if layout.FPS % fps:
        raise ValueError(f"fps {fps}: the data is at {layout.FPS} Hz; export at {layout.FPS} or a divisor of it")
    if codec not in CODECS:
        raise ValueError(f"video codec {codec!r}: expected one of {', '.join(CODECS)}")
    out = Path(out)
    if out.exists():
        raise FileExistsError(f"{out} exists; export writes a new dataset folder")
    encoder, options = CODECS[codec]
    if encoder not in av.codecs_available:
        raise ValueError(f"video codec {codec}: this PyAV build has no {encoder} encoder")
    every = layout.FPS // fps
    tmp = out.parent / f".tmp-{out.name}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir(parents=True)
    try:
        totals = _write(list(episodes), tmp, fps, every, encoder, options, episodes_per_file, chunks_size,
                        robot_type, progress)
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return totals


def _write(episodes: list[ExportEpisode], root: Path, fps: int, every: int, encoder: str, options: dict,
           per_file: int, chunks_size: int, robot_type: str, progress) -> dict:
    if not episodes:
        raise ValueError("no episodes to export")
    tasks: dict[str, int] = {}
    rows: list[dict] = []
    all_states, all_actions, all_env = [], [], []
    image_moments = {key: _Moments() for key in CAMERA_KEYS.values()}
    index = 0
    size = None
    env_dim = None
    for file_number, first in enumerate(range(0, len(episodes), per_file)):
        chunk, file = divmod(file_number, chunks_size)  # LeRobot's numbering of the i-th file
        members = episodes[first: first + per_file]
        writers = {}
        containers = {}
        data: dict[str, list] = {k: [] for k in (STATE, ACTION, ENVIRONMENT, "timestamp", "frame_index",
                                                 "episode_index", "index", "task_index")}
        video_t = 0.0
        try:
            for ep in members:
                cache = CacheEpisode(ep.cache_uri)
                values = cache.states_actions()
                stop = len(values) if ep.stop is None else ep.stop
                steps = np.arange(ep.start, stop, every)
                if len(steps) == 0:
                    raise EpisodeError(cache.name, f"window {ep.start}:{stop} holds no step", ep.cache_uri)
                states, actions = values[steps, : layout.DIM], values[steps, layout.DIM:]
                env = cache.environment_state()
                env = None if env is None else env[steps]
                if env is not None and env_dim not in (None, env.shape[1]):
                    raise EpisodeError(cache.name, f"environment state of width {env.shape[1]}, the export's "
                                                   f"others have {env_dim}", ep.cache_uri)
                env_dim = env.shape[1] if env is not None else env_dim
                wanted, t = set(steps.tolist()), 0
                ep_moments = {key: _Moments() for key in CAMERA_KEYS.values()}
                for k, stacked in enumerate(cache.frames()):
                    if k not in wanted:
                        continue
                    views = np.split(stacked, len(layout.CAMERA_ROLES), axis=0)
                    if size is None:
                        size = views[0].shape[:2]
                    for role, view in zip(layout.CAMERA_ROLES, views, strict=True):
                        key = CAMERA_KEYS[role]
                        if key not in writers:
                            path = root / VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file)
                            path.parent.mkdir(parents=True, exist_ok=True)
                            containers[key] = av.open(str(path), "w", format="mp4")
                            stream = containers[key].add_stream(encoder, rate=fps, options=options)
                            stream.height, stream.width = view.shape[:2]
                            stream.pix_fmt = "yuv420p"
                            writers[key] = [stream, 0]
                        stream, count = writers[key]
                        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(view), format="rgb24")
                        frame.pts, frame.time_base = count, Fraction(1, fps)
                        containers[key].mux(stream.encode(frame))
                        writers[key][1] = count + 1
                        ep_moments[key].add(view)
                        image_moments[key].add(view)
                    t += 1
                if t != len(steps):
                    raise EpisodeError(cache.name, f"{t} of the window's {len(steps)} frames decoded", ep.cache_uri)
                n = len(steps)
                episode_index = len(rows)
                task_index = tasks.setdefault(ep.prompt, len(tasks))
                data[STATE].append(states)
                data[ACTION].append(actions)
                if env is not None:
                    data[ENVIRONMENT].append(env)
                data["timestamp"] += (np.arange(n) / fps).astype(np.float32).tolist()
                data["frame_index"] += list(range(n))
                data["episode_index"] += [episode_index] * n
                data["index"] += list(range(index, index + n))
                data["task_index"] += [task_index] * n
                stats = {STATE: _stats(states), ACTION: _stats(actions),
                         **({ENVIRONMENT: _stats(env)} if env is not None else {}),
                         **{k: m.stats(n) for k, m in ep_moments.items()}}
                rows.append({
                    "episode_index": episode_index, "tasks": [ep.prompt], "length": n,
                    "dataset_from_index": index, "dataset_to_index": index + n,
                    "data/chunk_index": chunk, "data/file_index": file,
                    **{f"videos/{k}/{f}": v for k in CAMERA_KEYS.values() for f, v in (
                        ("chunk_index", chunk), ("file_index", file), ("from_timestamp", video_t),
                        ("to_timestamp", video_t + n / fps))},
                    "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                    **{f"stats/{k}/{s}": v for k, d in stats.items() for s, v in d.items()},
                    "abc/dataset": ep.dataset, "abc/episode_id": ep.episode_id, "abc/operator_id": ep.operator_id,
                    "abc/start_step": ep.start, "abc/stop_step": stop})
                video_t += n / fps
                index += n
                all_states.append(states)
                all_actions.append(actions)
                if env is not None:
                    all_env.append(env)
                if progress is not None:
                    progress()
        finally:
            for key, (stream, _) in writers.items():
                containers[key].mux(stream.encode(None))
                containers[key].close()
        if data[ENVIRONMENT] and len(data[ENVIRONMENT]) != len(members):
            raise ValueError("some episodes of the export record an environment state and some do not")
        table = pa.table({
            STATE: _vectors(data[STATE]), ACTION: _vectors(data[ACTION]),
            **({ENVIRONMENT: _vectors(data[ENVIRONMENT])} if data[ENVIRONMENT] else {}),
            "timestamp": pa.array(data["timestamp"], type=pa.float32()),
            **{k: pa.array(data[k], type=pa.int64()) for k in ("frame_index", "episode_index", "index",
                                                                "task_index")}})
        path = root / DATA_PATH.format(chunk_index=chunk, file_index=file)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)

    (root / EPISODES_PATH.format(chunk_index=0, file_index=0)).parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), root / EPISODES_PATH.format(chunk_index=0, file_index=0))
    _write_tasks(root, tasks)
    h, w = size
    features = {
        STATE: {"dtype": "float32", "shape": [layout.DIM], "names": list(layout.JOINT_NAMES)},
        ACTION: {"dtype": "float32", "shape": [layout.DIM], "names": list(layout.JOINT_NAMES)},
        **({ENVIRONMENT: {"dtype": "float32", "shape": [env_dim], "names": None}} if all_env else {}),
        **{key: {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                 "info": {"video.height": h, "video.width": w, "video.codec": "av1" if "av1" in encoder else "h264",
                          "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": fps,
                          "video.channels": 3, "has_audio": False}} for key in CAMERA_KEYS.values()},
        **{k: {"dtype": d, "shape": [1], "names": None} for k, d in (
            ("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"), ("index", "int64"),
            ("task_index", "int64"))}}
    for f in features.values():
        if f["dtype"] != "video":
            f["fps"] = fps
    stats = {STATE: _stats(np.concatenate(all_states)), ACTION: _stats(np.concatenate(all_actions)),
             **({ENVIRONMENT: _stats(np.concatenate(all_env))} if all_env else {}),
             **{k: m.stats(index) for k, m in image_moments.items()}}
    (root / "meta/stats.json").write_text(json.dumps(stats, indent=1))
    info = {"codebase_version": "v3.0", "robot_type": robot_type, "total_episodes": len(rows),
            "total_frames": index, "total_tasks": len(tasks), "chunks_size": chunks_size,
            "data_files_size_in_mb": 100, "video_files_size_in_mb": 500, "fps": fps,
            "splits": {"train": f"0:{len(rows)}"}, "data_path": DATA_PATH, "video_path": VIDEO_PATH,
            "features": features}
    (root / "meta/info.json").write_text(json.dumps(info, indent=1))
    return {"episodes": len(rows), "frames": index, "tasks": len(tasks)}


def _write_tasks(root: Path, tasks: dict[str, int]) -> None:
    """meta/tasks.parquet as pandas writes a DataFrame indexed by the task string, with a task_index column."""
    table = pa.table({"task_index": pa.array(list(tasks.values()), type=pa.int64()),
                      "task": pa.array(list(tasks), type=pa.string())})
    pandas = {"index_columns": ["task"], "column_indexes": [], "pandas_version": "2.2.3",
              "creator": {"library": "pyarrow", "version": pa.__version__},
              "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                           "numpy_type": "int64", "metadata": None},
                          {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
                           "metadata": None}]}
    pq.write_table(table.replace_schema_metadata({b"pandas": json.dumps(pandas).encode()}),
                   root / "meta/tasks.parquet")
