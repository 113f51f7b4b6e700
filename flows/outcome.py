"""How a data flow ends when nothing it was asked for could be done: it raises `NothingDone`, so its run is marked
failed in Prefect and the CLI exits with EXIT_NOTHING_DONE. The episodes' failures stay recorded in the catalog
with their reasons; a flow that did part of its work completes, and its result counts what failed."""

from __future__ import annotations


class NothingDone(RuntimeError):
    """Not one episode came through a stage (or there was none to take)."""

    def __init__(self, message: str, dataset: str | None = None):
        super().__init__(message)
        self.dataset = dataset


def check_done(stage: str, done: int, failed: int, dataset: str | None) -> None:
    """Raise `NothingDone` when every episode `stage` took on failed."""
    if failed and not done:
        raise NothingDone(f"{dataset or 'every dataset'}: all {failed} episodes failed to {stage} (`abc status` "
                          "lists them with their reasons)", dataset)
