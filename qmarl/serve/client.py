"""A small client for the policy server (standard library only): what a robot or a fleet gateway
runs; the token goes only to the server it is given for, over TLS where the URL says https."""

from __future__ import annotations

import json
import ssl
import urllib.error
import urllib.request

import numpy as np

from qmarl.errors import QmarlError

__all__ = ["PolicyClient", "free_port"]


class _NoRedirect(urllib.request.HTTPRedirectHandler):
    """Follows no redirect: the token goes to the server it was given for, nowhere else."""

    def redirect_request(self, req, fp, code, msg, headers, newurl):
        return None  # urllib then raises the 3xx as an HTTPError


class PolicyClient:
    """``PolicyClient("https://host:8000", token=None, cafile=None)``: act, act_batch, policy,
    health. ``cafile``: the PEM certificate(s) to trust for HTTPS (e.g. a self-signed one);
    without it, the system's. A redirect is an error, never followed (with the token)."""

    def __init__(
        self, url: str, token: str | None = None, timeout: float = 30.0, cafile: str | None = None
    ):
        self.url, self.token, self.timeout = url.rstrip("/"), token, timeout
        handlers = [_NoRedirect]
        if cafile is not None or self.url.lower().startswith("https:"):
            try:
                context = ssl.create_default_context(cafile=cafile)
            except (OSError, ssl.SSLError) as exc:
                raise QmarlError(f"{cafile}: cannot load it as CA certificates ({exc})") from None
            handlers.append(urllib.request.HTTPSHandler(context=context))
        self._opener = urllib.request.build_opener(*handlers)

    def _call(self, method: str, path: str, body: dict | None = None) -> dict:
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.url + path, data=data, method=method)
        req.add_header("Content-Type", "application/json")
        if self.token:
            req.add_header("Authorization", f"Bearer {self.token}")
        try:
            with self._opener.open(req, timeout=self.timeout) as resp:
                return json.loads(resp.read())
        except urllib.error.HTTPError as exc:
            where = f"{self.url}{path}: HTTP {exc.code}"
            if 300 <= exc.code < 400:
                to = exc.headers.get("Location", "elsewhere")
                raise QmarlError(f"{where}: a redirect to {to}, not followed") from None
            try:
                detail = json.loads(exc.read() or b"{}").get("detail", exc.reason)
            except (ValueError, AttributeError, OSError):
                detail = exc.reason
            raise QmarlError(f"{where}: {detail}") from None
        except (urllib.error.URLError, OSError) as exc:
            raise QmarlError(f"{self.url}{path}: cannot reach the policy server ({exc})") from None
        except ValueError as exc:
            raise QmarlError(f"{self.url}{path}: the answer is not JSON ({exc})") from None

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
