"""Our client of the policy protocol (`abc_core.robot.policy_server`), as the deployment loop uses it: a deadline on
every answer, and a dead or stalled server reported as `PolicyUnavailable`, never as a hang."""

from __future__ import annotations

import numpy as np
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from abc_core.robot import wire


class PolicyUnavailable(RuntimeError):
    """The policy server is gone, did not answer in time, or answered with an error."""


class PolicyClient:
    def __init__(self, url: str, api_key: str | None = None, timeout: float = 2.0, connect_timeout: float = 10.0):
        self.url, self.timeout = url, timeout
        self._late = False  # an answer timed out: it may still arrive, and would be read as the next one's
        headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        try:
            self._ws: ClientConnection = connect(url, additional_headers=headers, compression=None, max_size=None,
                                                 open_timeout=connect_timeout)
            self.metadata: dict = wire.unpackb(self._ws.recv(timeout=connect_timeout))
        except (OSError, TimeoutError, ConnectionClosed) as exc:
            raise PolicyUnavailable(f"no policy server at {url}: {exc}") from exc

    def infer(self, observation: dict) -> dict:
        """The server's answer: {"actions": (chunk, 14), "prefix_length", "server_timing"}."""
        if self._late:
            raise PolicyUnavailable(f"the policy server at {self.url} missed a deadline; connect again")
        try:
            self._ws.send(wire.packb(observation))
            answer = self._ws.recv(timeout=self.timeout)
        except TimeoutError as exc:
            self._late = True
            raise PolicyUnavailable(f"the policy server at {self.url} did not answer within {self.timeout:.1f} s"
                                    ) from exc
        except (OSError, ConnectionClosed) as exc:
            raise PolicyUnavailable(f"lost the policy server at {self.url}: {exc}") from exc
        if isinstance(answer, str):
            raise PolicyUnavailable(f"the policy server at {self.url} refused the observation: {answer}")
        answer = wire.unpackb(answer)
        answer["actions"] = np.asarray(answer["actions"], np.float64)
        return answer

    def close(self) -> None:
        self._ws.close()
