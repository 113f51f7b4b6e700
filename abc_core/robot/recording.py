"""Recording while the robot runs: an `EpisodeRecorder` fed through a queue by its own thread, so encoding the
three cameras never delays a control tick."""

from __future__ import annotations

import queue
import threading
from pathlib import Path

import numpy as np

from abc_core.formats.recorder import EpisodeRecorder
from abc_core.video.encode import EncoderSettings

_END = object()


class BackgroundRecorder:
    def __init__(self, root: Path, episode_id: str, task: str,
                 encoder: EncoderSettings = EncoderSettings(crf=20, threads=1), backlog: int = 900):
        self.recorder = EpisodeRecorder(root, episode_id, task, encoder)
        self._queue: queue.Queue = queue.Queue(maxsize=backlog)  # a full queue blocks: memory stays bounded
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._drain, name=f"recorder-{episode_id}", daemon=True)
        self._thread.start()

    def _drain(self) -> None:
        while (item := self._queue.get()) is not _END:
            if self._error is None:
                try:
                    self.recorder.add(*item[:3], intervention=item[3], time_s=item[4])
                except BaseException as exc:  # reported by finish(); the control loop goes on
                    self._error = exc

    def add(self, images: dict, state: np.ndarray, action: np.ndarray, intervention: bool = False,
            time_s: float | None = None) -> None:
        self._queue.put((images, np.asarray(state, float), np.asarray(action, float), intervention, time_s))

    def finish(self, **meta) -> Path:
        """Wait for the backlog, then write the episode folder (atomically, see `EpisodeRecorder.finish`)."""
        self._queue.put(_END)
        self._thread.join()
        if self._error is not None:
            self.recorder.abort()
            raise RuntimeError(f"recording episode {self.recorder.episode_id} failed: {self._error}") from self._error
        return self.recorder.finish(**meta)

    def abort(self) -> None:
        self._queue.put(_END)
        self._thread.join()
        self.recorder.abort()
