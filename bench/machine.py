"""What every benchmark prints beside its figures: the load of this shared machine."""

from __future__ import annotations

import os
from pathlib import Path


def machine_load() -> str:
    """Load averages over 1, 5 and 15 minutes."""
    one, five, fifteen = os.getloadavg()
    return f"{one:.2f} / {five:.2f} / {fifteen:.2f}"


def use_workspace(home: Path) -> None:
    """Point the pipeline and Prefect (its temporary server, which the flows start) at `home`. Call before
    importing flows."""
    (home / "prefect").mkdir(parents=True, exist_ok=True)
    os.environ["ABC_HOME"] = str(home)
    os.environ["PREFECT_HOME"] = str(home / "prefect")
    os.environ["PREFECT_SERVER_ANALYTICS_ENABLED"] = "false"
    os.environ["DO_NOT_TRACK"] = "1"
    # the first start of a temporary server migrates its database: more than the default 20 s on a busy machine
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "180")
