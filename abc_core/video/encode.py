"""Write the stacked training-cache MP4: H.264, GOP 30, no B-frames, time base 1/15360, +faststart (its verifier,
`verify_cache_video`, is in `abc_core.video.cache`)."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from abc_core import layout

X264_PARAMS = f"keyint={layout.GOP}:min-keyint={layout.GOP}:scenecut=0:bframes=0:open-gop=0"


@dataclass(frozen=True)
class EncoderSettings:
    crf: int = 18
    preset: str = "fast"
    #: libx264 threads per video; 0 lets x264 choose. Use 1 when episodes are encoded in parallel.
    threads: int = 0


class VideoWriter:
    """Appends RGB frames to an MP4 with the ABC cache layout (the stream opens on the first frame's size)."""

    def __init__(self, path: Path, settings: EncoderSettings = EncoderSettings()):
        self.path = Path(path)
        self.settings = settings
        self.count = 0
        self._stream = None
        self._container = av.open(str(path), "w", format="mp4", options={
            "movflags": "+faststart", "video_track_timescale": str(layout.MP4_TIME_BASE)})

    def write(self, image: np.ndarray) -> None:
        if self._stream is None:
            s = self.settings
            self._stream = self._container.add_stream("libx264", rate=layout.FPS, options={
                "crf": str(s.crf), "preset": s.preset, "g": str(layout.GOP), "keyint_min": str(layout.GOP),
                "bf": "0", "sc_threshold": "0", "x264-params": X264_PARAMS,
            })
            self._stream.height, self._stream.width = image.shape[:2]
            self._stream.pix_fmt = "yuv420p"
            self._stream.codec_context.time_base = Fraction(1, layout.FPS)
            self._stream.thread_count = s.threads
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
        frame.pts, frame.time_base = self.count, Fraction(1, layout.FPS)
        self._container.mux(self._stream.encode(frame))
        self.count += 1

    def close(self) -> int:
        """Flush and close; returns the number of frames written."""
        try:
            if self._stream is None:
                raise ValueError(f"{self.path}: no frames to encode")
            self._container.mux(self._stream.encode(None))
        finally:
            self._container.close()
        return self.count

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self._container.close()


def encode_video(frames: Iterable[np.ndarray], path: Path, settings: EncoderSettings = EncoderSettings()) -> int:
    """Encode (H, W, 3) uint8 RGB frames into `path`; return the frame count."""
    writer = VideoWriter(path, settings)
    with writer:
        for image in frames:
            writer.write(image)
    return writer.count
