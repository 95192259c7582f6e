"""The policy server: answers equal the in-process policy, bad requests get 4xx, tokens matter."""

import json
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request

import numpy as np
import pytest

pytest.importorskip("fastapi")
pytest.importorskip("httptools")

from qmarl.errors import QmarlError  # noqa: E402
from qmarl.run.evaluate import load_policy  # noqa: E402
from qmarl.run.rollout import Policy  # noqa: E402
from qmarl.serve.client import PolicyClient, free_port  # noqa: E402

TOKEN = "s3cret-token-of-the-tests"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("serve")
    run = root / "run"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "qmarl",
            "train",
            "--scheme",
            "proposed",
            "--updates",
            "1",
            "--episode-rounds",
            "2",
            "--out",
            str(run),
            "--quiet",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    (root / "token").write_text(TOKEN + "\n")
    port = free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "qmarl",
            "serve",
            str(run),
            "--port",
            str(port),
            "--token-file",
            str(root / "token"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    url = f"http://127.0.0.1:{port}"
    for _ in range(1200):  # the server imports torch and builds the factory first: allow 2 min
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                break
        except OSError:
            if proc.poll() is not None:
                raise AssertionError(proc.stderr.read()) from None
            time.sleep(0.1)
    yield url, run
    proc.terminate()
    proc.wait(10)


def _raw(url, path, body: bytes | None, token: str | None = TOKEN, method="POST"):
    req = urllib.request.Request(url + path, data=body, method=method)
    req.add_header("Content-Type", "application/json")
    if token:
        req.add_header("Authorization", f"Bearer {token}")
    try:
        with urllib.request.urlopen(req, timeout=10) as resp:
            return resp.status, json.loads(resp.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


def test_act_equals_in_process_argmax_and_batch_equals_singles(server):
    url, run = server
    client = PolicyClient(url, TOKEN)
    _, actor = load_policy(run)
    obs = np.random.default_rng(0).random((12, 8)).astype(np.float32)
    expected = Policy(actor).act(obs, greedy=True)
    singles = [client.act(o, agent=f"amr_{k % 6}")["action"] for k, o in enumerate(obs)]
    batch = client.act_batch(obs)
    assert singles == expected.tolist() == [r["action"] for r in batch]
    first = batch[0]
    assert set(first["decoded"]) == {"warehouse", "quantity_kg", "quality_control"}
    assert abs(sum(first["probabilities"]) - 1) < 1e-5
    meta = client.policy()
    trainable = sum(p.numel() for p in actor.parameters() if p.requires_grad)
    assert trainable >= 54  # the circuit's angles, and the default's input and output weights
    assert (meta["scheme"], meta["parameters"], meta["circuit"]["qubits"]) == (
        "proposed",
        trainable,
        8,
    )


def _evaluate(run, *extra) -> subprocess.CompletedProcess:
    args = [sys.executable, "-m", "qmarl", "evaluate", str(run), "--episodes", "1", "--json"]
    return subprocess.run([*args, *extra], capture_output=True, text=True, timeout=300)


def test_remote_evaluation_asks_the_server_and_equals_in_process(server):
    url, run = server
    client = PolicyClient(url, TOKEN)
    local = _evaluate(run)
    assert local.returncode == 0, local.stderr
    before = client.health()["requests"]
    remote = _evaluate(run, "--policy-url", url, "--token-file", str(run.parent / "token"))
    assert remote.returncode == 0, remote.stderr
    # one /act_batch per decision round: 1 episode of the run's 2 rounds
    assert client.health()["requests"] - before == 2
    assert json.loads(remote.stdout)["policy"] == url
    assert json.loads(local.stdout)["metrics"] == json.loads(remote.stdout)["metrics"]


def test_remote_evaluation_against_a_dead_or_refusing_server_fails_in_one_line(server, tmp_path):
    url, run = server
    wrong = tmp_path / "wrong"
    wrong.write_text("not-the-token\n")
    cases = [
        (f"http://127.0.0.1:{free_port()}", run.parent / "token", "cannot reach the policy server"),
        (url, wrong, "HTTP 401: missing or wrong bearer token"),
    ]
    for target, token_file, message in cases:
        r = _evaluate(run, "--policy-url", target, "--token-file", str(token_file))
        lines = r.stderr.splitlines()
        assert r.returncode == 2 and len(lines) == 1 and message in lines[0], r.stderr
        assert lines[0].startswith("qmarl evaluate: error: ") and r.stdout == ""


def test_bad_requests_get_4xx_with_one_line_and_the_server_survives(server):
    url, _ = server
    good = [0.1] * 8
    cases = [
        ("/act", json.dumps({"observation": [0.1] * 3}).encode(), TOKEN, 422, "has 3 entries"),
        ("/act", b'{"observation": [NaN, 0, 0, 0, 0, 0, 0, 0]}', TOKEN, 422, "NaN"),
        ("/act", json.dumps({"observation": [5.0] * 8}).encode(), TOKEN, 422, "outside [0, 1]"),
        (
            "/act",
            json.dumps({"observation": good, "agent": "amr_99"}).encode(),
            TOKEN,
            404,
            "unknown agent id 'amr_99'",
        ),
        (
            "/act_batch",
            json.dumps({"observations": [good] * 1025}).encode(),
            TOKEN,
            413,
            "exceeds the limit",
        ),
        ("/act", b"{not json", TOKEN, 400, "malformed JSON"),
        ("/act", json.dumps({"obs": good}).encode(), TOKEN, 422, "observation"),
        ("/act", json.dumps({"observation": good}).encode(), None, 401, "bearer token"),
        ("/act", json.dumps({"observation": good}).encode(), "wrong", 401, "bearer token"),
    ]
    for path, body, token, status, message in cases:
        code, payload = _raw(url, path, body, token)
        assert code == status and message in payload["detail"] and "\n" not in payload["detail"], (
            path,
            code,
            payload,
        )
        assert "Traceback" not in json.dumps(payload)
    # an oversized body is refused from its Content-Length, before it is read
    host, port = url.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=10) as sock:
        sock.sendall(
            f"POST /act HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {TOKEN}\r\nContent-Type: application/json\r\nContent-Length: {2 << 20}\r\n\r\n".encode()
        )
        reply = ""
        while "exceeds" not in reply:
            chunk = sock.recv(4096).decode()
            if not chunk:
                break
            reply += chunk
    assert reply.startswith("HTTP/1.1 413") and "exceeds" in reply
    code, health = _raw(url, "/health", None, method="GET")
    assert code == 200 and health["status"] == "ok"


def test_client_reports_server_errors_as_one_line(server):
    url, _ = server
    with pytest.raises(QmarlError, match="HTTP 401"):
        PolicyClient(url, None).act([0.1] * 8)
    with pytest.raises(QmarlError, match="cannot reach"):
        PolicyClient(f"http://127.0.0.1:{free_port()}", TOKEN, timeout=2).health()


def test_committed_openapi_schema_matches_the_server(server):
    from pathlib import Path

    url, _ = server
    committed = json.loads((Path(__file__).parent.parent / "docs" / "openapi.json").read_text())
    code, live = _raw(url, "/openapi.json", None, method="GET")  # behind the token, too
    assert code == 200, live
    assert (
        sorted(committed["paths"])
        == sorted(live["paths"])
        == ["/act", "/act_batch", "/health", "/policy"]
    )
    assert committed["components"]["schemas"].keys() == live["components"]["schemas"].keys()
