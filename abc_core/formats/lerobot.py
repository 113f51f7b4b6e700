"""Reads LeRobot datasets on disk (codebase v3.0 and v2.1) into `Episode`s: one source URI per episode index,
the 14-D vectors and camera roles taken from the dataset's named features through a `LeRobotMapping`.

What is read, field by field (LeRobot's documented layout; nothing else in the dataset is relied on):

- `meta/info.json`: `codebase_version` ("v3.0", or "v2.x" for the per-episode layout), `fps`, `data_path`
  and `video_path` (format templates), `chunks_size` (v2.x: episodes per chunk), and `features`: per key a
  dict with `dtype` ("video" for cameras), `shape` (vectors `[n]`; videos `[height, width, channels]`, read
  through `names` when it names them) and, for videos, `info["video.width"]` / `info["video.height"]`.
- v3.0, `meta/episodes/chunk-*/file-*.parquet`, one row per episode: `episode_index`, `tasks` (list of task
  strings), `length`, `data/chunk_index`, `data/file_index`, and per video key `videos/<key>/chunk_index`,
  `videos/<key>/file_index`, `videos/<key>/from_timestamp`, `videos/<key>/to_timestamp` (seconds into the
  shared MP4). `meta/tasks.parquet` (task strings as the `task` index column, `task_index`) only when an
  episode row lists no tasks.
- v2.x, `meta/episodes.jsonl` (`episode_index`, `tasks`, `length`) and `meta/tasks.jsonl` (`task_index`,
  `task`, again only as a fallback); one parquet and one MP4 per episode, placed by the templates with
  `episode_chunk = episode_index // chunks_size`.
- Data parquet: the mapped state and action columns (fixed-size or variable lists), `episode_index` (to pick
  one episode's rows out of a shared v3.0 file), `frame_index` (row order) and `task_index` (task fallback).
"""

from __future__ import annotations

import json
import string
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from abc_core import layout
from abc_core.episode import Episode, EpisodeError, Frames, episode_name
from abc_core.formats.source import source_path, source_uri, unreadable
from abc_core.video.decode import count_video_frames, iter_video

INFO_PATH = "meta/info.json"
EPISODES_DIR = "meta/episodes"
TASKS_PARQUET = "meta/tasks.parquet"
EPISODES_JSONL = "meta/episodes.jsonl"
TASKS_JSONL = "meta/tasks.jsonl"

#: Candidate feature keys per camera role, tried in order; these are the names bimanual LeRobot datasets
#: (ALOHA and its descendants) use most.
DEFAULT_CAMERAS: dict[str, tuple[str, ...]] = {
    "top": ("observation.images.cam_high", "observation.images.top", "observation.images.cam_top"),
    "left": ("observation.images.cam_left_wrist", "observation.images.left_wrist",
             "observation.images.wrist_left"),
    "right": ("observation.images.cam_right_wrist", "observation.images.right_wrist",
              "observation.images.wrist_right"),
}


@dataclass
class LeRobotMapping:
    """How one LeRobot dataset's features map onto the ABC layout. Built from the per-dataset `options`
    the catalog keeps, so every field accepts JSON-ish values (lists for tuples)."""

    #: Feature key of the proprioceptive state vector.
    state_key: str = "observation.state"
    #: Feature key of the action vector.
    action_key: str = "action"
    #: Feature key of the privileged world state (e.g. object poses in simulation), read where the dataset has it.
    environment_key: str = "observation.environment_state"
    #: For each of our 14 slots (left joints 1-6, left gripper, right joints 1-6, right gripper), the position
    #: in the source state vector it is taken from.
    state_indices: Sequence[int] = tuple(range(layout.DIM))
    #: The same for the action vector.
    action_indices: Sequence[int] = tuple(range(layout.DIM))
    #: Camera role -> feature key, or a list of candidate keys tried in order. Roles left out keep the
    #: defaults in `DEFAULT_CAMERAS`.
    cameras: Mapping[str, str | Sequence[str]] = field(default_factory=dict)
    #: (lo, hi) of the source gripper values; when given, both grippers of states and actions become
    #: (v - lo) / (hi - lo) clipped to [0, 1]. Without it they are kept as stored (assumed already in [0, 1]).
    gripper_range: Sequence[float] | None = None

    def __post_init__(self) -> None:
        for name in ("state_key", "action_key", "environment_key"):
            if not isinstance(getattr(self, name), str) or not getattr(self, name):
                raise ValueError(f"LeRobotMapping.{name} must be a non-empty feature key, "
                                 f"got {getattr(self, name)!r}")
        for name in ("state_indices", "action_indices"):
            indices = tuple(getattr(self, name))
            if len(indices) != layout.DIM:
                raise ValueError(f"LeRobotMapping.{name} has {len(indices)} entries, expected {layout.DIM} "
                                 f"(one source position per slot of {list(layout.JOINT_NAMES)})")
            bad = [i for i in indices if not isinstance(i, int | np.integer) or isinstance(i, bool) or i < 0]
            if bad:
                raise ValueError(f"LeRobotMapping.{name} must hold non-negative integers, got {bad}")
            setattr(self, name, tuple(int(i) for i in indices))
        unknown = sorted(set(self.cameras) - set(layout.CAMERA_ROLES))
        if unknown:
            raise ValueError(f"LeRobotMapping.cameras has unknown role(s) {unknown}, "
                             f"expected some of {list(layout.CAMERA_ROLES)}")
        merged: dict[str, tuple[str, ...]] = {}
        for role in layout.CAMERA_ROLES:
            keys = self.cameras.get(role, DEFAULT_CAMERAS[role])
            keys = (keys,) if isinstance(keys, str) else tuple(keys)
            if not keys or not all(isinstance(k, str) and k for k in keys):
                raise ValueError(f"LeRobotMapping.cameras[{role!r}] must be a feature key or a list of them, "
                                 f"got {self.cameras.get(role)!r}")
            merged[role] = keys
        self.cameras = merged
        if self.gripper_range is not None:
            lo_hi = tuple(self.gripper_range)
            if len(lo_hi) != 2 or not all(np.isfinite(v) for v in lo_hi) or not lo_hi[0] < lo_hi[1]:
                raise ValueError(f"LeRobotMapping.gripper_range must be (lo, hi) with lo < hi, "
                                 f"got {self.gripper_range!r}")
            self.gripper_range = (float(lo_hi[0]), float(lo_hi[1]))


class _Bad(Exception):
    """A problem with the dataset, raised below `read`/`discover`, which know whom to blame."""

    def __init__(self, message: str, path: Path | None = None):
        super().__init__(message)
        self.message, self.path = message, path


@dataclass(frozen=True)
class _Dataset:
    root: Path
    info: dict

    @classmethod
    def open(cls, root: Path) -> _Dataset:
        path = root / INFO_PATH
        if problem := unreadable(path, INFO_PATH):
            raise _Bad(f"{problem} (not a LeRobot dataset root)", path)
        try:
            info = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise _Bad(f"cannot parse {INFO_PATH}: {e}", path) from e
        for key in ("codebase_version", "fps", "features", "data_path"):
            if key not in info:
                raise _Bad(f"{INFO_PATH} has no {key!r}", path)
        version = str(info["codebase_version"])
        if not version.startswith(("v2.", "v3.")):
            raise _Bad(f"{INFO_PATH}: codebase_version {version!r}, expected v3.0 or v2.1", path)
        if version.startswith("v2.") and "chunks_size" not in info:
            raise _Bad(f"{INFO_PATH} has no 'chunks_size' (needed to place {version} episode files)", path)
        return cls(root, info)

    @property
    def version(self) -> str:
        return str(self.info["codebase_version"])

    @property
    def v3(self) -> bool:
        return self.version.startswith("v3.")

    def feature(self, key: str, what: str) -> dict:
        features = self.info["features"]
        if key not in features:
            raise _Bad(f"missing feature {key!r} ({what}) in {INFO_PATH}; features: {sorted(features)}",
                       self.root / INFO_PATH)
        return features[key]

    # --- episode metadata -------------------------------------------------------------------------------

    def _episode_files(self) -> list[Path]:
        files = sorted((self.root / EPISODES_DIR).glob("chunk-*/file-*.parquet"))
        if not files:
            raise _Bad(f"no episode metadata under {EPISODES_DIR}/chunk-*/file-*.parquet",
                       self.root / EPISODES_DIR)
        return files

    def _jsonl(self, rel: str) -> list[dict]:
        path = self.root / rel
        if problem := unreadable(path, rel):
            raise _Bad(problem, path)
        try:
            return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        except ValueError as e:
            raise _Bad(f"cannot parse {rel}: {e}", path) from e

    def episode_indices(self) -> list[int]:
        if self.v3:
            return sorted(int(i) for f in self._episode_files()
                          for i in pq.read_table(f, columns=["episode_index"]).column(0).to_pylist())
        return sorted(int(row["episode_index"]) for row in self._jsonl(EPISODES_JSONL))

    def episode_meta(self, index: int) -> dict:
        if self.v3:
            for f in self._episode_files():
                # Per-episode stats columns can be wide and are not needed here.
                columns = [c for c in pq.read_schema(f).names if not c.startswith("stats/")]
                rows = pq.read_table(f, columns=columns, filters=[("episode_index", "=", index)]).to_pylist()
                if rows:
                    return _require(rows[0], ("length", "data/chunk_index", "data/file_index"), f)
            raise _Bad(f"episode {index} is not in {EPISODES_DIR}/*/*.parquet", self.root / EPISODES_DIR)
        for row in self._jsonl(EPISODES_JSONL):
            if int(row["episode_index"]) == index:
                return _require(row, ("length",), self.root / EPISODES_JSONL)
        raise _Bad(f"episode {index} is not in {EPISODES_JSONL}", self.root / EPISODES_JSONL)

    def task_by_index(self, task_index: int) -> str:
        if self.v3:
            path = self.root / TASKS_PARQUET
            if problem := unreadable(path, TASKS_PARQUET):
                raise _Bad(problem, path)
            table = pq.read_table(path)
            # LeRobot writes the task strings as the pandas index, named "task" (unnamed in older writers).
            text = next((c for c in ("task", "__index_level_0__") if c in table.column_names), None)
            if text is None or "task_index" not in table.column_names:
                raise _Bad(f"{TASKS_PARQUET} has columns {table.column_names}, expected task and task_index",
                           path)
            rows = dict(zip(table.column("task_index").to_pylist(), table.column(text).to_pylist(),
                            strict=True))
        else:
            rows = {int(r["task_index"]): r["task"] for r in self._jsonl(TASKS_JSONL)}
        if task_index not in rows:
            raise _Bad(f"task_index {task_index} is not in {TASKS_PARQUET if self.v3 else TASKS_JSONL}")
        return str(rows[task_index])

    # --- files ------------------------------------------------------------------------------------------

    def file(self, template: str, **fields: object) -> Path:
        """The file info.json's `template` (data_path, video_path) names for `fields`. The template may use only
        those fields, by name and format spec (no attribute or index lookups), and the path must stay inside the
        dataset root as written (no absolute path, no `..`); symbolic links inside it are followed."""
        text = self.info[template]
        info = self.root / INFO_PATH
        if not isinstance(text, str):
            raise _Bad(f"{INFO_PATH}: {template} {ascii(text)}, expected a path template", info)
        for _, name, _, _ in string.Formatter().parse(text):
            if name is not None and name not in fields:
                raise _Bad(f"{INFO_PATH}: {template} {ascii(text)} uses {{{name}}}; expected only "
                           f"{', '.join('{' + f + '}' for f in fields)}", info)
        rel = Path(text.format(**fields))
        if rel.is_absolute() or ".." in rel.parts:
            raise _Bad(f"{INFO_PATH}: {template} {ascii(text)} names {ascii(str(rel))}, outside the dataset root",
                       info)
        return self.root / rel

    def data_file(self, index: int, meta: dict) -> Path:
        if self.v3:
            return self.file("data_path", chunk_index=meta["data/chunk_index"], file_index=meta["data/file_index"])
        return self.file("data_path", episode_chunk=index // int(self.info["chunks_size"]), episode_index=index)

    def video(self, index: int, meta: dict, key: str) -> tuple[Path, float | None, float | None]:
        """The MP4 holding `key` for this episode and, for v3.0, the [from, to) window in it (seconds)."""
        if "video_path" not in self.info or not self.info["video_path"]:
            raise _Bad(f"{INFO_PATH} has no video_path", self.root / INFO_PATH)
        if self.v3:
            prefix = f"videos/{key}/"
            missing = [c for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")
                       if prefix + c not in meta]
            if missing:
                raise _Bad(f"episode metadata has no {[prefix + c for c in missing]}",
                           self.root / EPISODES_DIR)
            path = self.file("video_path", video_key=key, chunk_index=meta[prefix + "chunk_index"],
                             file_index=meta[prefix + "file_index"])
            return path, float(meta[prefix + "from_timestamp"]), float(meta[prefix + "to_timestamp"])
        return self.file("video_path", episode_chunk=index // int(self.info["chunks_size"]), video_key=key,
                         episode_index=index), None, None


def _require(row: dict, keys: tuple[str, ...], path: Path) -> dict:
    missing = [k for k in keys if row.get(k) is None]
    if missing:
        raise _Bad(f"episode {row.get('episode_index')} metadata has no {missing}", path)
    return row


def _root_and_index(uri: str) -> tuple[Path, int]:
    root, fragment = source_path(uri)
    if "episode_index" not in fragment:
        raise ValueError(f"{uri}: expected a LeRobot source URI ending in #episode_index=N")
    return root, int(fragment["episode_index"])


def detect(path: Path) -> bool:
    path = Path(path)
    return path.is_dir() and (path / INFO_PATH).is_file()


def discover(path: Path, **options: object) -> list[str]:
    LeRobotMapping(**options)  # a bad mapping should fail here, once, rather than once per episode
    root = Path(path)
    try:
        indices = _Dataset.open(root).episode_indices()
    except _Bad as e:
        raise ValueError(f"{e.path or root}: {e.message}") from e
    return [source_uri(root, episode_index=i) for i in indices]


def guess_id(uri: str) -> str:
    return f"{_root_and_index(uri)[1]:06d}"


def read(uri: str, **options: object) -> Episode:
    mapping = LeRobotMapping(**options)
    root, index = _root_and_index(uri)
    name = episode_name(f"{index:06d}")
    try:
        return _read(_Dataset.open(root), index, mapping, uri).validate()
    except _Bad as e:
        raise EpisodeError(name, e.message, e.path or root) from e


def _read(ds: _Dataset, index: int, mapping: LeRobotMapping, uri: str) -> Episode:
    name = episode_name(f"{index:06d}")
    fps = ds.info["fps"]
    if fps != layout.FPS:
        raise _Bad(f"dataset fps is {fps}; our clock is {layout.FPS} Hz and resampling LeRobot data is not "
                   "supported", ds.root / INFO_PATH)
    meta = ds.episode_meta(index)
    length = int(meta["length"])

    state_width = _vector_width(ds, mapping.state_key, "state", mapping.state_indices)
    action_width = _vector_width(ds, mapping.action_key, "action", mapping.action_indices)
    data_path = ds.data_file(index, meta)
    if problem := unreadable(data_path, f"data file {data_path.relative_to(ds.root)}"):
        raise _Bad(problem, data_path)
    has_environment = mapping.environment_key in ds.info["features"]
    table = _episode_rows(data_path, index, [mapping.state_key, mapping.action_key]
                          + ([mapping.environment_key] if has_environment else []))
    if table.num_rows != length:
        raise _Bad(f"{table.num_rows} data rows for episode {index}, its metadata says length {length}",
                   data_path)
    states = _vectors(table, mapping.state_key, state_width, data_path)[:, mapping.state_indices]
    actions = _vectors(table, mapping.action_key, action_width, data_path)[:, mapping.action_indices]
    environment = None
    if has_environment:
        width = _vector_width(ds, mapping.environment_key, "environment state", (0,))
        environment = _vectors(table, mapping.environment_key, width, data_path)
    if mapping.gripper_range is not None:
        lo, hi = mapping.gripper_range
        grippers = list(layout.GRIPPER_INDICES)
        for arr in (states, actions):
            arr[:, grippers] = np.clip((arr[:, grippers] - lo) / (hi - lo), 0.0, 1.0)

    cameras = _resolve_cameras(ds, mapping)
    videos: dict[str, tuple[Path, float | None, float | None]] = {}
    for role, key in cameras.items():
        path, start, end = ds.video(index, meta, key)
        if problem := unreadable(path, f"video file {path.relative_to(ds.root)} for camera {role} ({key})"):
            raise _Bad(problem, path)
        try:
            count = count_video_frames(path) if start is None else _count_frames_in_window(path, start, end)
        except av.FFmpegError as e:
            raise _Bad(f"cannot read video for camera {role} ({key}): {e}", path) from e
        if count != length:
            where = "" if start is None else f" in [{start:.3f}, {end:.3f}) s"
            raise _Bad(f"{count} video frames{where} for camera {role} ({key}), {length} data rows", path)
        videos[role] = (path, start, end)

    tasks = list(meta.get("tasks") or [])
    if not tasks and length:
        first = _episode_rows(data_path, index, ["task_index"]).column("task_index")[0].as_py()
        tasks = [ds.task_by_index(int(first))]

    return Episode(
        episode_id=f"{index:06d}",
        task=str(tasks[0]) if tasks else "",
        prompt=str(tasks[0]) if tasks else "",
        states=states,
        actions=actions,
        frames=_frame_source(name, videos, length),
        camera_resolutions={role: _resolution(ds.info["features"][key]) for role, key in cameras.items()},
        source_uri=uri,
        source_format="lerobot",
        t0_ns=0,
        extra={"lerobot_version": ds.version, "fps": fps, "camera_keys": dict(cameras)},
        environment_state=environment,
    )


def _vector_width(ds: _Dataset, key: str, what: str, indices: tuple[int, ...]) -> int:
    shape = ds.feature(key, what).get("shape") or []
    if len(shape) != 1:
        raise _Bad(f"feature {key!r} has shape {shape} in {INFO_PATH}, expected a vector [n]",
                   ds.root / INFO_PATH)
    width = int(shape[0])
    if max(indices) >= width:
        raise _Bad(f"{what} indices reach position {max(indices)} but feature {key!r} is {width} wide",
                   ds.root / INFO_PATH)
    return width


def _episode_rows(path: Path, index: int, columns: list[str]) -> pa.Table:
    try:
        names = pq.read_schema(path).names
    except pa.ArrowException as e:
        raise _Bad(f"cannot read data file: {e}", path) from e
    missing = [c for c in [*columns, "episode_index"] if c not in names]
    if missing:
        raise _Bad(f"data file has no column(s) {missing}; columns: {names}", path)
    wanted = [*columns, "episode_index"] + (["frame_index"] if "frame_index" in names else [])
    # A v3.0 data file holds many episodes; the filter lets parquet skip the other row groups.
    table = pq.read_table(path, columns=wanted, filters=[("episode_index", "=", index)])
    if "frame_index" in names:
        table = table.take(pc.sort_indices(table.column("frame_index")))
    return table


def _vectors(table: pa.Table, key: str, width: int, path: Path) -> np.ndarray:
    column = table.column(key).combine_chunks()
    if column.null_count:
        raise _Bad(f"column {key!r} has {column.null_count} null rows", path)
    if pa.types.is_fixed_size_list(column.type):
        got = {column.type.list_size}
    elif pa.types.is_list(column.type) or pa.types.is_large_list(column.type):
        got = set(pc.list_value_length(column).to_pylist())
    else:
        raise _Bad(f"column {key!r} has type {column.type}, expected a list of numbers", path)
    if got and got != {width}:
        raise _Bad(f"column {key!r} has vectors of width {sorted(got)}, {INFO_PATH} says {width}", path)
    values = column.flatten().to_numpy(zero_copy_only=False).astype(np.float64)
    return values.reshape(len(column), width)


def _resolve_cameras(ds: _Dataset, mapping: LeRobotMapping) -> dict[str, str]:
    features = ds.info["features"]
    videos = sorted(k for k, f in features.items() if f.get("dtype") == "video")
    out = {}
    for role, candidates in mapping.cameras.items():
        key = next((k for k in candidates if k in features), None)
        if key is None:
            raise _Bad(f"no feature for camera role {role!r}: tried {list(candidates)}; video features: "
                       f"{videos} (set cameras={{{role!r}: ...}} in the dataset options)",
                       ds.root / INFO_PATH)
        if features[key].get("dtype") != "video":
            raise _Bad(f"feature {key!r} (camera {role}) has dtype {features[key].get('dtype')!r}; only "
                       "video features are supported", ds.root / INFO_PATH)
        out[role] = key
    return out


def _resolution(feature: dict) -> tuple[int, int]:
    """(width, height) of a video feature, from its `info` when present, else from its shape."""
    info = feature.get("info") or {}
    if "video.width" in info and "video.height" in info:
        return int(info["video.width"]), int(info["video.height"])
    shape, names = list(feature["shape"]), feature.get("names") or []
    if isinstance(names, list) and "height" in names and "width" in names:
        return int(shape[names.index("width")]), int(shape[names.index("height")])
    return int(shape[1]), int(shape[0])  # LeRobot's convention: (height, width, channels)


def _count_frames_in_window(path: Path, start_s: float, end_s: float) -> int:
    """Packets whose timestamps fall in [start_s, end_s) under the same half-frame tolerance `iter_video`
    applies. Shared v3.0 files run to hundreds of MB, so this seeks to the window and demuxes (no decode)
    only until the decode timestamps pass its end: every later packet is displayed later still."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        eps = 0.5 / float(stream.average_rate or stream.guessed_rate or layout.FPS)
        if start_s > 0:
            container.seek(int(max(0.0, start_s - eps) / stream.time_base), stream=stream, backward=True)
        count = 0
        for packet in container.demux(stream):
            if packet.dts is not None and float(packet.dts * stream.time_base) >= end_s - eps:
                break
            if packet.size and packet.pts is not None:
                count += start_s - eps <= float(packet.pts * stream.time_base) < end_s - eps
        return count


def _frame_source(name: str, videos: dict[str, tuple[Path, float | None, float | None]], length: int):
    def frames() -> Iterator[Frames]:
        streams = {role: iter_video(path, start, end) for role, (path, start, end) in videos.items()}
        try:
            for step in range(length):
                out = {}
                for role, stream in streams.items():
                    image = next(stream, None)
                    if image is None:
                        raise EpisodeError(name, f"video for camera {role} ended after {step} frames, "
                                                 f"expected {length}", videos[role][0])
                    out[role] = image
                yield out
        finally:
            for stream in streams.values():
                stream.close()

    return frames
