"""A small client for the policy server (standard library only)."""

from __future__ import annotations

import json
import urllib.error
import urllib.request

import numpy as np

from qmarl.errors import QmarlError

__all__ = ["PolicyClient", "free_port"]


class PolicyClient:
    """``PolicyClient("http://127.0.0.1:8000", token=None)``: act, act_batch, policy, health."""

    def __init__(self, url: str, token: str | None = None, timeout: float = 30.0):
        self.url, self.token, self.timeout = url.rstrip("/"), token, timeout

    def _call(self, method: str, path: str, body: dict | None = None) -> dict:
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.url + path, data=data, method=method)
        req.add_header("Content-Type", "application/json")
        if self.token:
            req.add_header("Authorization", f"Bearer {self.token}")
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as resp:
                return json.loads(resp.read())
        except urllib.error.HTTPError as exc:
            detail = json.loads(exc.read() or b"{}").get("detail", exc.reason)
            raise QmarlError(f"{self.url}{path}: HTTP {exc.code}: {detail}") from None
        except (urllib.error.URLError, OSError) as exc:
            raise QmarlError(f"{self.url}{path}: cannot reach the policy server ({exc})") from None

    def act(self, observation, agent: str | None = None) -> dict:
        body = {"observation": [float(v) for v in observation]}
        if agent is not None:
            body["agent"] = agent
        return self._call("POST", "/act", body)

    def act_batch(self, observations, agents: list[str] | None = None) -> list[dict]:
        body = {"observations": np.asarray(observations, float).tolist()}
        if agents is not None:
            body["agents"] = agents
        return self._call("POST", "/act_batch", body)["results"]

    def actions(self, observations) -> np.ndarray:
        """Just the actions for a batch (the act function of remote evaluation)."""
        return np.array([r["action"] for r in self.act_batch(observations)])

    def policy(self) -> dict:
        return self._call("GET", "/policy")

    def health(self) -> dict:
        return self._call("GET", "/health")


def free_port() -> int:
    """A currently free TCP port on the loopback interface."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
