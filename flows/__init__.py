"""Prefect flows, one module per stage, plus the flows that chain them.

Prefect's temporary server (what a flow starts when no PREFECT_API_URL is set) runs in a session of its own and
dies with the process that started it. A SIGTERM or Ctrl-C to our process group then leaves it up while the flow
run reports how it ended; then the server is stopped on exit, within seconds, where it used to be killed with us
and the run spent minutes retrying a dead API. A killed process (SIGKILL) takes its server with it, where it
used to leave an orphan.

A parent-death signal goes when the *thread* that forked the child ends, not the process: Prefect starts the server
from whichever thread first needs the API (a worker thread among them), and a server forked there dies with it, the
run then retrying a dead API for minutes. So the server is forked from a daemon thread of our own, which lasts
until the process ends, and it sets the signal itself, in a small Python step before it becomes the server: code
run between fork and exec (`preexec_fn`) can deadlock in a process with threads, and did."""

from __future__ import annotations

import os
import queue
import subprocess
import sys
import threading
from concurrent.futures import Future

from prefect.server.api import server as _server

#: run as `python -c _BECOME PARENT_PID COMMAND...`: a SIGTERM when the forking thread ends (or has already ended),
#: then the command in this very process, which keeps the signal (Linux clears it on fork, not on exec)
_BECOME = ("import ctypes, os, signal, sys\n"
           "ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG\n"
           "if os.getppid() != int(sys.argv[1]):\n"
           "    sys.exit(1)\n"
           "os.execv(sys.argv[2], sys.argv[2:])\n")
_FORKS: dict[int, queue.SimpleQueue] = {}  # by process: a forked child has none of its parent's threads


def _forker() -> queue.SimpleQueue:
    """This process's forking thread's queue of (Popen arguments, Future); the thread starts on first use."""
    if os.getpid() not in _FORKS:
        requests = _FORKS[os.getpid()] = queue.SimpleQueue()

        def serve() -> None:
            while True:
                (args, kwargs), done = requests.get()
                try:
                    done.set_result(subprocess.Popen(*args, **kwargs))
                except BaseException as error:  # handed to the caller, whose call it was
                    done.set_exception(error)

        threading.Thread(target=serve, name="prefect-server-parent", daemon=True).start()
    return _FORKS[os.getpid()]


class _ServerSubprocess:
    """`subprocess` as Prefect's server module sees it: the one process it starts, its temporary server, gets a
    session of its own and a parent-death signal."""

    def __getattr__(self, name: str):
        return getattr(subprocess, name)

    @staticmethod
    def Popen(args, **kwargs) -> subprocess.Popen:  # noqa: N802 - subprocess's name
        command = [sys.executable, "-c", _BECOME, str(os.getpid()), *args]
        done: Future = Future()
        _forker().put((((command,), {**kwargs, "start_new_session": True}), done))
        return done.result()


_server.subprocess = _ServerSubprocess()
