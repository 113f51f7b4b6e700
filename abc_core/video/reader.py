"""Random access to cache episodes by path or s3:// URI. Frame k's GOP is known from k alone and its bytes from
the MP4's sample table, so a read seeks once and fetches exactly the packets from the keyframe to the target;
a run of consecutive frames decodes forward without seeking again. Open readers are kept per process (LRU)."""

from __future__ import annotations

import json
import os
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path

import av
import numpy as np

from abc_core import layout
from abc_core.episode import EpisodeError
from abc_core.video.cache import METADATA, VIDEO, verify_cache_video
from abc_core.video.frame_index import FrameIndex, sample_positions
from abc_core.video.mp4_samples import read_sample_table
from abc_core.video.storage import join_uri, open_source, read_bytes

#: PyAV reads through a buffer of this size; its default (32 KB) reads far past a short GOP.
BUFFER_SIZE = 4096


BACKENDS = ("pyav", "torchcodec")


class FrameReader:
    """`backend`: "pyav" (default) or "torchcodec" (0.13 with Debian's ffmpeg, fed the analytic index as its
    frame mappings so it scans nothing); both read through the same counting byte source."""

    def __init__(self, episode_uri: str | Path, *, client=None, backend: str = "pyav"):
        if backend not in BACKENDS:
            raise ValueError(f"unknown backend {backend!r}; expected one of {BACKENDS}")
        self.backend = backend
        self.uri = str(episode_uri)
        self._client = client
        self.metadata = json.loads(read_bytes(join_uri(self.uri, METADATA), client=client))
        self.num_frames = int(self.metadata["num_steps"])
        self.index = FrameIndex(self.num_frames)
        self.roles = list(self.metadata.get("camera_roles", layout.CAMERA_ROLES))
        self.cameras = list(self.metadata["cameras"])
        self._source = open_source(join_uri(self.uri, VIDEO), client=client)
        self.samples = read_sample_table(self._source)
        self._packets = None
        self._next = None  # the frame the decoder yields next without seeking, if positioned
        self._container = self._decoder = None
        self._source.seek(0)  # the sample table was read from the header; decoders open from the start
        if backend == "torchcodec":
            from torchcodec.decoders import VideoDecoder

            mappings = {"frames": [{"pts": self.index.pts(k), "duration": self.index.pts_per_frame,
                                    "key_frame": k % self.index.gop == 0} for k in range(self.num_frames)]}
            self._decoder = VideoDecoder(self._source, dimension_order="NHWC",
                                         custom_frame_mappings=json.dumps(mappings))
        else:
            self._container = av.open(self._source, "r", format="mp4", buffer_size=BUFFER_SIZE)
            self._stream = self._container.streams.video[0]
            self._stream.thread_type = "NONE"  # one packet in, one frame out: nothing held back

    @property
    def bytes_read(self) -> int:
        return self._source.bytes_read

    @property
    def requests(self) -> int:
        return self._source.requests

    def _prefetch(self, first: int, last: int) -> None:
        """One request for the packets of frames first..last, plus the one buffer the demuxer reads past them."""
        start, end = self.samples.byte_range(first, last)
        self._source.prefetch(start, min(end + BUFFER_SIZE, self._source.size))

    def _decode_gop_pyav(self, key: int, targets: list[int], out: dict[int, np.ndarray]) -> None:
        first, last = targets[0], targets[-1]
        positioned = self._next is not None and self._next // self.index.gop * self.index.gop == key
        if positioned and self._next <= first:  # a run: decode on from where the decoder stands
            self._prefetch(self._next, last)
        else:
            self._prefetch(key, last)
            self._container.seek(self.index.pts(key), stream=self._stream, backward=True, any_frame=False)
            self._stream.codec_context.flush_buffers()
            self._packets = self._container.demux(self._stream)
        wanted = set(targets)
        for packet in self._packets:
            if not packet.size:
                continue
            for frame in self._stream.codec_context.decode(packet):
                k = frame.pts // self.index.pts_per_frame
                self._next = k + 1
                if k in wanted:
                    out[k] = frame.to_ndarray(format="rgb24")
                if k >= last:
                    return
        self._no_frame(last)

    def _no_frame(self, k: int):
        """Frame k is not where the index says: say why, which is most often a file changed after indexing."""
        try:
            verify_cache_video(join_uri(self.uri, VIDEO), self.num_frames, Path(self.uri).name, client=self._client)
        except EpisodeError as e:
            raise ValueError(f"{self.uri}: cannot read frame {k}: {VIDEO} no longer has the layout it was indexed "
                             f"with ({e.reason}); it changed after indexing: re-encode the episode") from e
        raise ValueError(f"{self.uri}: video ended before frame {k}")

    def _decode_gop_torchcodec(self, key: int, targets: list[int], out: dict[int, np.ndarray]) -> None:
        self._prefetch(key, targets[-1])
        out.update(zip(targets, self._decoder.get_frames_at(targets).data.numpy(), strict=True))

    def stacked(self, indices: Sequence[int]) -> np.ndarray:
        """(N, 3·S, S, 3) uint8 stacked frames at `indices` (any order, repeats allowed)."""
        wanted = sorted({int(k) for k in indices})
        by_gop: dict[int, list[int]] = {}
        for k in wanted:
            by_gop.setdefault(self.index.keyframe(k), []).append(k)
        decode = self._decode_gop_torchcodec if self._decoder is not None else self._decode_gop_pyav
        got: dict[int, np.ndarray] = {}
        for key, targets in by_gop.items():
            decode(key, targets, got)
        return np.stack([got[int(k)] for k in indices])

    def frames(self, indices: Sequence[int]) -> dict[str, np.ndarray]:
        """Per camera role, (N, S, S, 3) uint8 frames at `indices`, split from the stack in metadata order."""
        stacked = self.stacked(indices)
        s = stacked.shape[2]
        return {role: stacked[:, n * s: (n + 1) * s] for n, role in enumerate(self.roles)}

    def close(self) -> None:
        if self._container is not None:
            self._container.close()
        self._decoder = None
        self._source.close()


class ReaderPool:
    """Open readers of this process, least recently used dropped first. A forked child never uses its parent's
    readers (their file positions are shared with the parent): it opens its own."""

    def __init__(self, capacity: int = 32):
        self.capacity = capacity
        self._readers: OrderedDict[str, FrameReader] = OrderedDict()
        self._pid = os.getpid()

    def get(self, uri: str | Path, client=None) -> FrameReader:
        if os.getpid() != self._pid:
            self._readers, self._pid = OrderedDict(), os.getpid()
        uri = str(uri)
        reader = self._readers.get(uri)
        if reader is None:
            reader = self._readers[uri] = FrameReader(uri, client=client)
            while len(self._readers) > self.capacity:
                self._readers.popitem(last=False)[1].close()
        self._readers.move_to_end(uri)
        return reader

    def close(self) -> None:
        for reader in self._readers.values():
            reader.close()
        self._readers.clear()


POOL = ReaderPool()


def verify_index(episode_uri: str | Path, samples: int = 8, seed: int = 0, *, client=None) -> list[int]:
    """Check that frames read through the analytic index equal a sequential decode at sampled positions;
    returns the positions checked, raises ValueError naming the first mismatch."""
    reader = FrameReader(episode_uri, client=client)
    try:
        positions = sample_positions(reader.num_frames, samples, seed)
        wanted = set(positions)
        sequential: dict[int, np.ndarray] = {}
        with open_source(join_uri(reader.uri, VIDEO), client=client) as source, av.open(source, format="mp4") as c:
            stream = c.streams.video[0]
            stream.thread_type = "AUTO"
            for k, frame in enumerate(c.decode(stream)):
                if k in wanted:
                    sequential[k] = frame.to_ndarray(format="rgb24")
        if len(sequential) != len(wanted):
            raise ValueError(f"{reader.uri}: sequential decode stopped before frame {max(wanted)}")
        for k, image in zip(positions, reader.stacked(positions), strict=True):
            if not np.array_equal(image, sequential[k]):
                raise ValueError(f"{reader.uri}: frame {k} read through the index differs from the sequential decode")
        return positions
    finally:
        reader.close()
