"""Writes small LeRobot datasets (v3.0 and v2.1) on disk for tests, by hand after LeRobot's documented layout
(the `lerobot` package itself cannot be installed beside torch 2.13).

Each episode is a dict: `states` (T, n), `actions` (T, m), `frames` {video feature key: (T, H, W, 3) uint8},
`task` (str). Vectors are stored as float32, as LeRobot does.
"""

from __future__ import annotations

import json
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

V3_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V3_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
V3_EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V21_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V21_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"


ENVIRONMENT = "observation.environment_state"


def write_mp4(path: Path, frames: np.ndarray, fps: int = 30, codec: str = "libx264") -> None:
    """Encode (T, H, W, 3) RGB frames with constant frame duration 1/fps, pts starting at 0."""
    path.parent.mkdir(parents=True, exist_ok=True)
    # LeRobot's default is AV1 with a GOP of 2; x264 keeps its B-frames so decode order != display order.
    options = {"g": "2", "crf": "30", "preset": "12"} if codec == "libsvtav1" else {"g": "10"}
    with av.open(str(path), "w", format="mp4") as container:
        stream = container.add_stream(codec, rate=fps, options=options)
        stream.height, stream.width = frames.shape[1:3]
        stream.pix_fmt = "yuv420p"
        for i, image in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
            frame.pts, frame.time_base = i, Fraction(1, fps)
            container.mux(stream.encode(frame))
        container.mux(stream.encode(None))


def _write_json(path: Path, obj: object) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=4))


def _write_jsonl(path: Path, rows: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def _stats(values: np.ndarray) -> dict:
    """LeRobot's per-feature stats: min, max, mean, std over time, and the count."""
    v = values.astype(np.float64)
    return {"min": v.min(0).tolist(), "max": v.max(0).tolist(), "mean": v.mean(0).tolist(),
            "std": v.std(0).tolist(), "count": [len(v)]}


def _image_stats(frames: np.ndarray) -> dict:
    """Image stats are per channel, in [0, 1], shaped (3, 1, 1)."""
    v = frames.astype(np.float64).reshape(-1, 3) / 255.0
    per = {"min": v.min(0), "max": v.max(0), "mean": v.mean(0), "std": v.std(0)}
    out = {k: x.reshape(3, 1, 1).tolist() for k, x in per.items()}
    out["count"] = [len(frames)]
    return out


def _features(ep: dict, fps: int, state_key: str, action_key: str, codec: str, v3: bool) -> dict:
    n, m = ep["states"].shape[1], ep["actions"].shape[1]
    features: dict[str, dict] = {
        state_key: {"dtype": "float32", "shape": [n], "names": [f"s{i}" for i in range(n)]},
        action_key: {"dtype": "float32", "shape": [m], "names": [f"a{i}" for i in range(m)]},
    }
    if ENVIRONMENT in ep:  # LeRobot's key for the privileged world state (object poses in simulation)
        e = ep[ENVIRONMENT].shape[1]
        features[ENVIRONMENT] = {"dtype": "float32", "shape": [e], "names": [f"e{i}" for i in range(e)]}
    for key, frames in ep["frames"].items():
        h, w = frames.shape[1:3]
        features[key] = {
            "dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
            "info": {"video.height": h, "video.width": w,
                     "video.codec": "av1" if codec == "libsvtav1" else "h264", "video.pix_fmt": "yuv420p",
                     "video.is_depth_map": False, "video.fps": fps, "video.channels": 3, "has_audio": False},
        }
    for key, dtype in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                       ("index", "int64"), ("task_index", "int64")):
        features[key] = {"dtype": dtype, "shape": [1], "names": None}
    if v3:  # v3.0 records the fps on every non-video feature
        for f in features.values():
            if f["dtype"] != "video":
                f["fps"] = fps
    return features


def _task_indices(episodes: list[dict]) -> dict[str, int]:
    tasks: dict[str, int] = {}
    for ep in episodes:
        tasks.setdefault(ep["task"], len(tasks))
    return tasks


def _data_table(episodes: list[tuple[int, dict]], first_index: int, fps: int, tasks: dict[str, int],
                state_key: str, action_key: str, fixed_size: bool) -> pa.Table:
    """Rows of the given (episode_index, episode) pairs; `index` is global across the dataset."""
    cols: dict[str, list] = {k: [] for k in (state_key, action_key, ENVIRONMENT, "timestamp", "frame_index",
                                             "episode_index", "index", "task_index")}
    index = first_index
    for ep_index, ep in episodes:
        t = len(ep["states"])
        cols[state_key] += list(ep["states"].astype(np.float32))
        cols[action_key] += list(ep["actions"].astype(np.float32))
        if ENVIRONMENT in ep:
            cols[ENVIRONMENT] += list(ep[ENVIRONMENT].astype(np.float32))
        cols["timestamp"] += (np.arange(t) / fps).astype(np.float32).tolist()
        cols["frame_index"] += list(range(t))
        cols["episode_index"] += [ep_index] * t
        cols["index"] += list(range(index, index + t))
        cols["task_index"] += [tasks[ep["task"]]] * t
        index += t

    def vectors(rows: list[np.ndarray]) -> pa.Array:
        width = len(rows[0])
        flat = pa.array(np.concatenate(rows), type=pa.float32())
        if fixed_size:  # what the `datasets` library writes for a feature of shape (n,)
            return pa.FixedSizeListArray.from_arrays(flat, width)
        return pa.ListArray.from_arrays(pa.array(np.arange(0, len(flat) + 1, width, dtype=np.int32)), flat)

    return pa.table({
        state_key: vectors(cols[state_key]),
        action_key: vectors(cols[action_key]),
        **({ENVIRONMENT: vectors(cols[ENVIRONMENT])} if cols[ENVIRONMENT] else {}),
        "timestamp": pa.array(cols["timestamp"], type=pa.float32()),
        **{k: pa.array(cols[k], type=pa.int64())
           for k in ("frame_index", "episode_index", "index", "task_index")},
    })


def _groups(n: int, per_file: int | None, chunks_size: int) -> list[tuple[int, int, list[int]]]:
    """Split episode indices 0..n-1 into files of `per_file`, numbered (chunk, file) as LeRobot does: the file
    index runs up to chunks_size - 1, then the chunk index moves on."""
    per_file = per_file or n
    out = []
    chunk = file = 0
    for start in range(0, n, per_file):
        out.append((chunk, file, list(range(start, min(n, start + per_file)))))
        file += 1
        if file == chunks_size:
            chunk, file = chunk + 1, 0
    return out


def write_lerobot_v3(
    root: Path, episodes: list[dict], fps: int = 30, *, episodes_per_video_file: int | None = 2,
    episodes_per_data_file: int | None = None, episodes_per_meta_file: int | None = None,
    chunks_size: int = 1000,
    codec: str = "libx264", state_key: str = "observation.state", action_key: str = "action",
    robot_type: str = "aloha",
) -> Path:
    """A v3.0 dataset: episodes concatenated into shared data/video/metadata files (grouped independently, as
    LeRobot does by file size), each episode's video located by `from_timestamp`/`to_timestamp`."""
    root = Path(root)
    n = len(episodes)
    lengths = [len(ep["states"]) for ep in episodes]
    starts = np.concatenate([[0], np.cumsum(lengths)]).astype(int).tolist()
    tasks = _task_indices(episodes)
    rows: list[dict] = [{"episode_index": i, "tasks": [ep["task"]], "length": lengths[i],
                         "dataset_from_index": starts[i], "dataset_to_index": starts[i + 1]}
                        for i, ep in enumerate(episodes)]

    for chunk, file, members in _groups(n, episodes_per_data_file, chunks_size):
        table = _data_table([(i, episodes[i]) for i in members], starts[members[0]], fps, tasks,
                            state_key, action_key, fixed_size=True)
        path = root / V3_DATA_PATH.format(chunk_index=chunk, file_index=file)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path, row_group_size=16)  # small row groups so filtering by episode matters
        for i in members:
            rows[i].update({"data/chunk_index": chunk, "data/file_index": file})

    for key in episodes[0]["frames"]:
        for chunk, file, members in _groups(n, episodes_per_video_file, chunks_size):
            write_mp4(root / V3_VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file),
                      np.concatenate([episodes[i]["frames"][key] for i in members]), fps, codec)
            t = 0.0
            for i in members:
                rows[i].update({f"videos/{key}/chunk_index": chunk, f"videos/{key}/file_index": file,
                                f"videos/{key}/from_timestamp": t,
                                f"videos/{key}/to_timestamp": t + lengths[i] / fps})
                t += lengths[i] / fps

    for i, ep in enumerate(episodes):
        stats = {state_key: _stats(ep["states"]), action_key: _stats(ep["actions"]),
                 **{k: _image_stats(f) for k, f in ep["frames"].items()}}
        rows[i].update({f"stats/{k}/{s}": v for k, d in stats.items() for s, v in d.items()})
    for chunk, file, members in _groups(n, episodes_per_meta_file, chunks_size):
        for i in members:
            rows[i].update({"meta/episodes/chunk_index": chunk, "meta/episodes/file_index": file})
        path = root / V3_EPISODES_PATH.format(chunk_index=chunk, file_index=file)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist([rows[i] for i in members]), path)

    # tasks.parquet as pandas writes a DataFrame indexed by the task string ("task") with a task_index column.
    task_table = pa.table({"task_index": pa.array(list(tasks.values()), type=pa.int64()),
                           "task": pa.array(list(tasks), type=pa.string())})
    pandas_meta = {"index_columns": ["task"], "column_indexes": [], "pandas_version": "2.2.3", "creator":
                   {"library": "pyarrow", "version": pa.__version__},
                   "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                                "numpy_type": "int64", "metadata": None},
                               {"name": "task", "field_name": "task", "pandas_type": "unicode",
                                "numpy_type": "object", "metadata": None}]}
    task_table = task_table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
    pq.write_table(task_table, root / "meta/tasks.parquet")

    all_states = np.concatenate([ep["states"] for ep in episodes])
    all_actions = np.concatenate([ep["actions"] for ep in episodes])
    _write_json(root / "meta/stats.json", {
        state_key: _stats(all_states), action_key: _stats(all_actions),
        **{k: _image_stats(np.concatenate([ep["frames"][k] for ep in episodes]))
           for k in episodes[0]["frames"]}})
    _write_json(root / "meta/info.json", {
        "codebase_version": "v3.0", "robot_type": robot_type, "total_episodes": n, "total_frames": starts[-1],
        "total_tasks": len(tasks), "chunks_size": chunks_size, "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 500, "fps": fps, "splits": {"train": f"0:{n}"},
        "data_path": V3_DATA_PATH, "video_path": V3_VIDEO_PATH,
        "features": _features(episodes[0], fps, state_key, action_key, codec, v3=True)})
    return root


def write_lerobot_v21(
    root: Path, episodes: list[dict], fps: int = 30, *, chunks_size: int = 1000, codec: str = "libx264",
    state_key: str = "observation.state", action_key: str = "action", robot_type: str = "aloha",
) -> Path:
    """A v2.1 dataset: one parquet and one MP4 per camera per episode; chunk = episode_index // chunks_size.
    """
    root = Path(root)
    n = len(episodes)
    tasks = _task_indices(episodes)
    first = 0
    for i, ep in enumerate(episodes):
        chunk = i // chunks_size
        path = root / V21_DATA_PATH.format(episode_chunk=chunk, episode_index=i)
        path.parent.mkdir(parents=True, exist_ok=True)
        table = _data_table([(i, ep)], first, fps, tasks, state_key, action_key, fixed_size=False)
        pq.write_table(table, path)
        first += len(ep["states"])
        for key, frames in ep["frames"].items():
            write_mp4(root / V21_VIDEO_PATH.format(episode_chunk=chunk, video_key=key, episode_index=i),
                      frames, fps, codec)

    _write_jsonl(root / "meta/tasks.jsonl", [{"task_index": t, "task": s} for s, t in tasks.items()])
    _write_jsonl(root / "meta/episodes.jsonl", [
        {"episode_index": i, "tasks": [ep["task"]], "length": len(ep["states"])}
        for i, ep in enumerate(episodes)])
    _write_jsonl(root / "meta/episodes_stats.jsonl", [
        {"episode_index": i, "stats": {state_key: _stats(ep["states"]), action_key: _stats(ep["actions"]),
                                       **{k: _image_stats(f) for k, f in ep["frames"].items()}}}
        for i, ep in enumerate(episodes)])
    _write_json(root / "meta/info.json", {
        "codebase_version": "v2.1", "robot_type": robot_type, "total_episodes": n, "total_frames": first,
        "total_tasks": len(tasks), "total_videos": n * len(episodes[0]["frames"]),
        "total_chunks": (n + chunks_size - 1) // chunks_size, "chunks_size": chunks_size, "fps": fps,
        "splits": {"train": f"0:{n}"}, "data_path": V21_DATA_PATH, "video_path": V21_VIDEO_PATH,
        "features": _features(episodes[0], fps, state_key, action_key, codec, v3=False)})
    return root
