"""Prefect flows, one module per stage, plus the flows that chain them.

Prefect's temporary server (what a flow starts when no PREFECT_API_URL is set) runs in a session of its own and
dies with the process that started it. A SIGTERM or Ctrl-C to our process group then leaves it up while the flow
run reports how it ended; then the server is stopped on exit, within seconds, where it used to be killed with us
and the run spent minutes retrying a dead API. A killed process (SIGKILL) takes its server with it, where it
used to leave an orphan.

A parent-death signal goes when the *thread* that forked the child ends, not the process: Prefect starts the server
from whichever thread first needs the API (a worker thread among them), and a server forked there dies with it, the
run then retrying a dead API for minutes. So the server is forked from a thread of our own that lives as long as the
process."""

from __future__ import annotations

import ctypes
import functools
import os
import signal
import subprocess
from concurrent.futures import ThreadPoolExecutor

from prefect.server.api import server as _server

PR_SET_PDEATHSIG = 1
_PARENTS: dict[int, ThreadPoolExecutor] = {}  # by process (a forked child has none of its parent's threads)


def _parent() -> ThreadPoolExecutor:
    """This process's server parent: one thread, never shut down, so it lasts until the process ends."""
    return _PARENTS.setdefault(os.getpid(), ThreadPoolExecutor(1, thread_name_prefix="prefect-server-parent"))


def _die_with_parent(parent: int) -> None:
    """In the server's process, before it runs: SIGTERM when the parent goes (or has already gone)."""
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    if os.getppid() != parent:
        os._exit(1)


class _ServerSubprocess:
    """`subprocess` as Prefect's server module sees it: the one process it starts, its temporary server, gets a
    session of its own and a parent-death signal."""

    def __getattr__(self, name: str):
        return getattr(subprocess, name)

    @staticmethod
    def Popen(*args, **kwargs) -> subprocess.Popen:  # noqa: N802 - subprocess's name
        return _parent().submit(subprocess.Popen, *args, start_new_session=True,
                              preexec_fn=functools.partial(_die_with_parent, os.getpid()), **kwargs).result()


_server.subprocess = _ServerSubprocess()
