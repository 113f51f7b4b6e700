"""The training dataset: every step of the selected cache episodes as a sample of three camera images, the
normalized 14-D state and the normalized 30-step action chunk that follows, with prompt, operator and subtask.
Frames come through the per-process reader pool, so DataLoader workers keep their decoders open; when the whole
selection fits the memory allowed, each episode is decoded once and its frames kept at the model's size."""

from __future__ import annotations

import bisect
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from abc_core import layout
from abc_core.data.augment import AugmentConfig, augment_views
from abc_core.data.norm import NormStats, Stats, column_stats
from abc_core.sim.tool_space import in_space, widths
from abc_core.video.cache import CacheEpisode
from abc_core.video.reader import POOL

#: steps either side of a sample that its keyframe score compares (a third of a second)
KEYFRAME_HORIZON = 10


@dataclass(frozen=True)
class EpisodeRef:
    """What the dataset needs to know of one cache episode (the catalog's `select_episodes` rows)."""

    cache_uri: str
    dataset: str
    episode_id: str
    num_steps: int
    prompt: str = ""
    operator_id: str | None = None
    subtasks: tuple[tuple[int, int, str], ...] = ()
    #: a window of the episode's steps [start, stop) to sample from (DAgger's segments); a chunk ends with its
    #: window: steps past `stop` repeat the last action and are flagged as padding, so a chunk drawn from an
    #: intervention never runs on into the policy's own actions
    start: int = 0
    stop: int | None = None
    part: str | None = None  #: the training mixture's part it is drawn in (default: its dataset)

    @property
    def mixture_part(self) -> str:
        return self.part or self.dataset

    @property
    def steps(self) -> int:
        return (self.num_steps if self.stop is None else self.stop) - self.start

    def subtask_at(self, step: int) -> str:
        return next((label for start, end, label in self.subtasks if start <= step < end), "")


@dataclass(frozen=True)
class DataConfig:
    image_size: int = layout.IMAGE_SIZE  #: images are resized when the cache holds another size
    chunk: int = layout.CHUNK  #: future actions per sample; past the episode end the last action repeats
    augment: AugmentConfig | None = None  #: None: no augmentation (validation)
    seed: int = 0
    images: bool = True  #: False: state-and-action samples, no video decoded (a privileged-state policy's data)
    frame_memory_gb: float = 0.0  #: keep every decoded frame (at image_size) when the selection fits this; 0: never
    #: the space states and actions are given in (abc_core.sim.tool_space.ACTION_SPACES): "joint", the cache's
    #: own; "tool", tool-point poses by forward kinematics, the joints kept in the state
    action_space: str = "joint"
    #: what of the recorded environment state a sample carries (layout.ENVIRONMENT_TARGETS)
    environment_target: str = "pose"
    #: layout.ENVIRONMENT_AT: "step", a sample carries its own step's environment state; "start", its episode's
    #: first step's
    environment_at: str = "step"

    def __post_init__(self):
        if self.chunk < 1 or self.image_size < 8:
            raise ValueError(f"chunk {self.chunk} and image_size {self.image_size} must be >= 1 and >= 8")
        layout.check_environment_target(self.environment_target)
        layout.check_environment_at(self.environment_at)
        widths(self.action_space)


def environment_of(ep: EpisodeRef, target: str) -> np.ndarray | None:
    """The episode's recorded environment state as `target` (layout.ENVIRONMENT_TARGETS), None where it has none;
    a state the target cannot be read from is an error that names the episode."""
    env = CacheEpisode(ep.cache_uri).environment_state()
    try:
        return None if env is None else layout.environment_target(env, target)
    except ValueError as e:
        raise ValueError(f"episode {ep.episode_id} ({ep.cache_uri}): {e}") from None


def environment_stats(episodes: Sequence[EpisodeRef], target: str = "pose", at: str = "step") -> Stats | None:
    """Normalization stats of the episodes' recorded environment state as `target` (each episode once, however
    many windows of it are selected), over every step or (`at` "start") each episode's first, None where none has
    one; an episode whose width differs from the first's is an error that names it."""
    found, width = [], None
    for e in {e.cache_uri: e for e in episodes}.values():
        env = environment_of(e, target)
        if env is not None:
            width = width or env.shape[1]
            found.append(checked_width(e, env, width)[: 1 if at == "start" else None])
    return column_stats(found)[0] if found else None


def checked_width(ep: EpisodeRef, env: np.ndarray, width: int) -> np.ndarray:
    """`env`, unless its width is not `width`: then an error naming the episode."""
    if env.shape[1] != width:
        raise ValueError(f"episode {ep.episode_id} ({ep.cache_uri}): environment state {env.shape[1]} wide, "
                         f"expected {width} like the other episodes")
    return env


@dataclass
class ChunkDataset(Dataset):
    episodes: Sequence[EpisodeRef]
    norm: NormStats
    config: DataConfig = field(default_factory=DataConfig)
    #: given, each sample carries its step's environment state normalized with these stats (zeros, and
    #: `has_environment_state` False, in an episode that recorded none): an auxiliary training target
    environment: Stats | None = None
    #: given (cache_uri -> (T, cameras, summary width)), each sample carries its frame's precomputed vision
    #: features as "vision_features": a frozen encoder's, computed once per frame (the training loop's vision stage)
    features: Mapping[str, np.ndarray] | None = None

    def __post_init__(self):
        if not self.episodes:
            raise ValueError("no episodes selected")
        self._starts = np.concatenate([[0], np.cumsum([e.steps for e in self.episodes])]).tolist()
        self._arrays: OrderedDict[str, np.ndarray] = OrderedDict()
        self._environment: OrderedDict[str, np.ndarray | None] = OrderedDict()
        whole = {e.cache_uri: e.num_steps for e in self.episodes}  # windows of one episode share its frames
        #: what keeping every frame of the selected episodes at the model's size takes
        self.frame_bytes = sum(whole.values()) * len(layout.CAMERA_ROLES) * self.config.image_size ** 2 * 3
        self.keeps_frames = self.config.images and self.frame_bytes <= self.config.frame_memory_gb * 2 ** 30
        self._frames: dict[str, np.ndarray] = {}  #: cache_uri -> (T, cameras, S, S, 3), when they fit

    def __len__(self) -> int:
        return self._starts[-1]

    @property
    def state_dim(self) -> int:
        return widths(self.config.action_space)[0]

    def locate(self, index: int) -> tuple[EpisodeRef, int]:
        if not 0 <= index < len(self):
            raise IndexError(f"sample {index} outside [0, {len(self)})")
        e = bisect.bisect_right(self._starts, index) - 1
        return self.episodes[e], self.episodes[e].start + index - self._starts[e]

    def _states_actions(self, ep: EpisodeRef) -> np.ndarray:
        """The episode's states and actions in the configured space: (T, state width + action width)."""
        return _recent(self._arrays, ep.cache_uri,
                       lambda: in_space(CacheEpisode(ep.cache_uri).states_actions(), self.config.action_space))

    def __getitem__(self, index: int) -> dict:
        return self.sample(int(index), epoch=0)

    def sample(self, index: int, epoch: int) -> dict:
        """Sample `index` as drawn in `epoch`: the augmentation is seeded by (seed, epoch, index), so a sample
        looks different every time the training order comes round to it."""
        ep, k = self.locate(index)
        sa = self._states_actions(ep)
        end = len(sa) if ep.stop is None else min(ep.stop, len(sa))
        steps = np.arange(k, k + self.config.chunk)
        rows = np.minimum(steps, end - 1)
        d = self.state_dim
        return {
            **(self._images(ep, k, epoch, index) if self.config.images else {}),
            "state": torch.from_numpy(self.norm.state.normalize(sa[k, :d]).astype(np.float32)),
            "actions": torch.from_numpy(self.norm.actions.normalize(sa[rows, d:]).astype(np.float32)),
            "action_is_pad": torch.from_numpy(steps >= end),
            "prompt": ep.prompt,
            "operator_id": ep.operator_id or "",
            "subtask": ep.subtask_at(k),
            "dataset": ep.dataset,
            "episode_id": ep.episode_id,
            "step": k,
            **(self._environment_at(ep, k) if self.environment is not None else {}),
            **({"vision_features": torch.from_numpy(self.features[ep.cache_uri][k])}
               if self.features is not None else {}),
        }

    def _environment_at(self, ep: EpisodeRef, k: int) -> dict:
        env = _recent(self._environment, ep.cache_uri, lambda: environment_of(ep, self.config.environment_target))
        width = len(self.environment.mean)
        at = 0 if self.config.environment_at == "start" else k
        row = np.zeros(width) if env is None else self.environment.normalize(checked_width(ep, env, width)[at])
        return {"environment_state": torch.from_numpy(row.astype(np.float32)),
                "has_environment_state": torch.tensor(env is not None)}

    def keyframe_scores(self, horizon: int = KEYFRAME_HORIZON) -> np.ndarray:
        """(len(self),): how much each sample's next `horizon` actions change from its last `horizon`, in normalized
        units: ‖(a[k+h] − a[k]) − (a[k] − a[k−h])‖ within its episode (window). High where the motion starts,
        stops or turns, or a gripper opens or closes: where the next actions cannot be read off the motion so far
        and the images must decide; low in the middle of a reach, which proprio alone continues."""
        scores = []
        for ep in self.episodes:
            sa = self._states_actions(ep)
            end = len(sa) if ep.stop is None else min(ep.stop, len(sa))
            a = self.norm.actions.normalize(sa[:end, self.state_dim:])
            k = np.arange(ep.start, ep.start + ep.steps)
            ahead, behind = a[np.minimum(k + horizon, end - 1)], a[np.maximum(k - horizon, 0)]
            scores.append(np.linalg.norm(ahead - 2 * a[np.minimum(k, end - 1)] + behind, axis=1))
        return np.concatenate(scores)

    def start_scores(self, steps: int) -> np.ndarray:
        """(len(self),): 1 for the samples in the first `steps` of their episode (window), else 0. Where the arms
        still rest at home, only the images say where to go: a few frames in every long episode."""
        return np.concatenate([(np.arange(ep.steps) < steps).astype(np.float64) for ep in self.episodes])

    def _decoded(self, uri: str, steps: Sequence[int]) -> dict[str, np.ndarray]:
        """Per camera role, (N, S, S, 3) frames at `steps`, at the model's size."""
        return {r: resized(v, self.config.image_size) for r, v in POOL.get(uri).frames(steps).items()}

    def frames(self, uri: str) -> np.ndarray:
        """(T, cameras, S, S, 3): every frame of the episode at `uri` at the model's size, unaugmented (decoded in
        one pass, and kept when the selection's frames fit in memory)."""
        if uri in self._frames:
            return self._frames[uri]
        views = self._decoded(uri, range(POOL.get(uri).num_frames))
        frames = np.stack([views[r] for r in layout.CAMERA_ROLES], axis=1)
        if self.keeps_frames:
            self._frames[uri] = frames
        return frames

    def _images(self, ep: EpisodeRef, k: int, epoch: int, index: int) -> dict:
        if self.keeps_frames:  # the whole episode decoded in one pass, the first time any of its steps is drawn
            views = dict(zip(layout.CAMERA_ROLES, self.frames(ep.cache_uri)[k], strict=True))
        else:
            views = {role: frames[0] for role, frames in self._decoded(ep.cache_uri, [k]).items()}
        if self.config.augment is not None:
            views = augment_views(views, np.random.default_rng([self.config.seed, epoch, index]), self.config.augment)
        images = np.stack([views[r] for r in layout.CAMERA_ROLES]).transpose(0, 3, 1, 2)  # (3 cams, C, H, W)
        return {"images": torch.from_numpy(np.ascontiguousarray(images))}


def resized(frames: np.ndarray, size: int) -> np.ndarray:
    """(N, H, W, 3) frames at (N, size, size, 3), as the training data takes a cache's frames at the model's size
    (area interpolation); frames already that size are returned as they are."""
    if frames.shape[1] == size:
        return frames
    return np.stack([cv2.resize(f, (size, size), interpolation=cv2.INTER_AREA) for f in frames])


def _recent(store: OrderedDict, key: str, load, keep: int = 256):
    """`store[key]`, loaded on a miss; the `keep` most recently used entries stay."""
    if key not in store:
        store[key] = load()
        if len(store) > keep:
            store.popitem(last=False)
    store.move_to_end(key)
    return store[key]


def make_loader(dataset: Dataset, *, batch_size: int, sampler=None, workers: int = 0, **kwargs) -> DataLoader:
    """A DataLoader whose workers persist (and keep their decoders open) across epochs. Workers start from a
    forkserver: a plain fork of a process that has decoded video can deadlock in the child."""
    extra = {"persistent_workers": True, "multiprocessing_context": "forkserver"} if workers > 0 else {}
    return DataLoader(dataset, batch_size=batch_size, sampler=sampler, num_workers=workers, **extra, **kwargs)
