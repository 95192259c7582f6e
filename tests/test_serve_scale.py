"""The policy server at factory scale: the fast path answers exactly as the FastAPI routes, the
batcher forms one forward from concurrent requests, several processes share one port and count
together, and a server process that dies is replaced without a failed request."""

import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request

import numpy as np
import pytest
import torch
from cli_helpers import tiny_train

pytest.importorskip("fastapi")
pytest.importorskip("httptools")

from qmarl.cli import main  # noqa: E402
from qmarl.run.evaluate import load_policy  # noqa: E402
from qmarl.run.rollout import Policy  # noqa: E402
from qmarl.serve import MicroBatcher  # noqa: E402
from qmarl.serve.client import PolicyClient, free_port  # noqa: E402


class Counting(torch.nn.Module):
    """Logits = the observation itself; records each forward's batch size."""

    def __init__(self):
        super().__init__()
        self.sizes = []

    def forward(self, x):
        self.sizes.append(len(x))
        return x


def test_batcher_answers_concurrent_requests_with_one_forward_each_its_own_rows():
    actor = Counting()
    batcher = MicroBatcher(actor, "cpu", max_batch=1024, max_wait_ms=5.0)
    obs = [np.eye(8, dtype=np.float32)[[k, (k + 3) % 8]] for k in range(5)]

    async def go():
        return await asyncio.gather(*(batcher.submit(o) for o in obs))

    results = asyncio.run(go())
    assert actor.sizes == [10]  # five requests of two observations: one forward
    for k, (actions, probs) in enumerate(results):
        assert actions.tolist() == [k, (k + 3) % 8] and probs.shape == (2, 8)
    assert (batcher.requests, batcher.batches, batcher.observations) == (5, 1, 10)
    # a full batch is evaluated at once, the rest after the wait
    small = MicroBatcher(actor, "cpu", max_batch=4, max_wait_ms=5.0)
    actor.sizes.clear()

    async def go_small():
        return await asyncio.gather(*(small.submit(o) for o in obs))

    asyncio.run(go_small())
    assert actor.sizes == [4, 4, 2]


def test_processes_out_of_range_is_a_one_line_error(capfd):
    for bad in ("0", "65"):
        capfd.readouterr()
        code = main(["serve", "no-such-run", "--processes", bad])
        err = capfd.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and f"--processes must be in 1..64, got {bad}" in err[0]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    run = tmp_path_factory.mktemp("scale") / "run"
    assert main(tiny_train("proposed", run, "--drive", "abstract")) == 0
    return run


def _children(pid: int) -> list[int]:
    with open(f"/proc/{pid}/task/{pid}/children") as f:
        return [int(c) for c in f.read().split()]


def _post(url: str, path: str, body: bytes) -> tuple[int, dict]:
    req = urllib.request.Request(url + path, data=body, method="POST")
    req.add_header("Content-Type", "application/json")
    try:
        with urllib.request.urlopen(req, timeout=30) as resp:
            return resp.status, json.loads(resp.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


@pytest.mark.skipif(not os.path.exists("/proc/self/task"), reason="needs Linux /proc")
def test_two_processes_behind_one_port_answer_count_and_survive_a_kill(run_dir, capfd):
    port = free_port()
    cmd = [sys.executable, "-m", "qmarl", "serve", str(run_dir), "--port", str(port)]
    proc = subprocess.Popen(
        [*cmd, "--processes", "2"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )
    url = f"http://127.0.0.1:{port}"
    client = PolicyClient(url, timeout=30)
    try:
        for _ in range(1200):  # imports torch and builds the factory first
            try:
                if client.health()["processes"] == 2:
                    break
            except Exception:
                assert proc.poll() is None, proc.stderr.read()
                time.sleep(0.1)
        _, actor = load_policy(run_dir)
        obs = np.random.default_rng(1).random((40, 8)).round(6)
        expected = Policy(actor).act(obs.astype(np.float32), greedy=True).tolist()
        # each request on its own connection: the kernel spreads them over both processes
        got = [client.act(o)["action"] for o in obs]
        assert got == expected
        health = client.health()
        assert health["requests"] == 40 and min(health["process_requests"]) > 0, health
        # the fast path and the FastAPI route give the same answer: numbers as strings are
        # not the fast path's shape, so that request goes through pydantic
        fast = _post(url, "/act", json.dumps({"observation": obs[0].tolist()}).encode())
        slow = _post(url, "/act", json.dumps({"observation": [str(v) for v in obs[0]]}).encode())
        assert fast[0] == slow[0] == 200 and fast[1].keys() == slow[1].keys()
        huge = b'{"observation": [1' + b"0" * 400 + b", 0, 0, 0, 0, 0, 0, 0]}"  # beyond float
        code, payload = _post(url, "/act", huge)
        assert 400 <= code < 500 and "\n" not in payload["detail"], (code, payload)
        batch = _post(url, "/act_batch", json.dumps({"observations": obs[:3].tolist()}).encode())
        for other in (slow[1], batch[1]["results"][0]):  # float32 forwards: equal to 1e-6
            assert other["action"] == fast[1]["action"] and other["decoded"] == fast[1]["decoded"]
            assert np.allclose(other["probabilities"], fast[1]["probabilities"], atol=1e-6)
        assert [r["action"] for r in batch[1]["results"]] == expected[:3]
        # two requests pipelined on one connection (the second is read before the first is
        # answered): two answers, in order
        one = json.dumps({"observation": obs[0].tolist()}).encode()
        two = json.dumps({"observations": obs[1:3].tolist()}).encode()
        raw = b"".join(
            b"POST %s HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            b"Content-Length: %d\r\n\r\n%s" % (path, len(body), body)
            for path, body in ((b"/act", one), (b"/act_batch", two))
        )
        with socket.create_connection(("127.0.0.1", port), timeout=30) as sock:
            sock.sendall(raw)
            reader = sock.makefile("rb")
            answers = []
            for _ in range(2):
                assert reader.readline().startswith(b"HTTP/1.1 200")
                length = 0
                while (line := reader.readline()) != b"\r\n":
                    if line.lower().startswith(b"content-length:"):
                        length = int(line.split(b":")[1])
                answers.append(json.loads(reader.read(length)))
        assert answers[0]["action"] == expected[0]
        assert [r["action"] for r in answers[1]["results"]] == expected[1:3]
        # a second server on the same port does not join the first one's processes
        capfd.readouterr()
        assert main(["serve", str(run_dir), "--port", str(port), "--processes", "2"]) == 2
        err = capfd.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"cannot listen on 127.0.0.1:{port}" in err[0], err
        # kill one server process: it is restarted and no request fails meanwhile
        victim = _children(proc.pid)[0]
        os.kill(victim, signal.SIGKILL)
        again = [client.act(o)["action"] for o in obs]
        assert again == expected
        for _ in range(600):
            kids = _children(proc.pid)
            if len(kids) == 2 and victim not in kids:
                break
            time.sleep(0.1)
        assert len(kids) == 2 and victim not in kids
        assert client.health()["requests"] >= 80 + 3 + 2
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)
    assert proc.returncode == 0
    assert "server process" in proc.stderr.read()  # the restart was reported
