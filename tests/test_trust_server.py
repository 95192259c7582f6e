"""The policy server on a network it cannot trust: large bodies are answered, limits hold on
the bytes that arrive (not on what a header claims), idle and half-sent connections are
closed, one client cannot take every connection, SIGTERM stops it within a bound, the token
travels over TLS and is checked without a traceback, and the client never forwards it."""

import http.server
import json
import os
import shutil
import signal
import socket
import ssl
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import tiny_train

pytest.importorskip("fastapi")
pytest.importorskip("httptools")

from qmarl.cli import main  # noqa: E402
from qmarl.errors import QmarlError  # noqa: E402
from qmarl.run.evaluate import load_policy  # noqa: E402
from qmarl.run.rollout import Policy  # noqa: E402
from qmarl.serve.client import PolicyClient, free_port  # noqa: E402

TOKEN = "trust-server-token-0123456789"
WAIT = 60  # seconds a socket or a process may take before the test calls it a hang


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    run = tmp_path_factory.mktemp("trust") / "run"
    assert main(tiny_train("proposed", run, "--drive", "abstract")) == 0
    (run.parent / "token").write_text(TOKEN + "\n")
    return run


class Served:
    """A ``qmarl serve`` process on a free loopback port; its stderr goes to ``log``."""

    def __init__(self, run, flags, tmp: Path, token: str | None, scheme: str = "http"):
        self.port = free_port()
        self.url = f"{scheme}://127.0.0.1:{self.port}"
        self.log = tmp / f"serve-{self.port}.log"
        cmd = [sys.executable, "-m", "qmarl", "serve", str(run), "--port", str(self.port)]
        with open(self.log, "w") as err:
            self.proc = subprocess.Popen([*cmd, *flags], stdout=subprocess.DEVNULL, stderr=err)
        self.token = token

    def wait_ready(self, client: PolicyClient) -> None:
        for _ in range(1200):  # imports torch and builds the factory first: allow 2 minutes
            try:
                client.health()
                return
            except QmarlError:
                assert self.proc.poll() is None, self.log.read_text()
                time.sleep(0.1)
        raise AssertionError("the server did not answer /health in 2 minutes")

    def stderr(self) -> str:
        return self.log.read_text()

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(WAIT)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(WAIT)


@contextmanager
def serving(run, tmp, *flags, token=None, scheme="http", cafile=None):
    extra = ["--token-file", str(run.parent / "token")] if token else []
    s = Served(run, [*extra, *flags], tmp, token, scheme)
    try:
        s.wait_ready(_client(s.url, token, cafile, timeout=10))
        yield s
    finally:
        s.stop()


def _client(url: str, token: str | None, cafile: str | None = None, timeout: float = WAIT):
    return PolicyClient(url, token, timeout, **({} if cafile is None else {"cafile": cafile}))


def _request(
    port: int, raw: bytes, src: str | None = None, sock: socket.socket | None = None
) -> tuple[int, bytes]:
    """Send ``raw`` and read one response: (status, body); (0, b"") if the server closed."""
    own = sock is None
    if own:
        sock = _connect(port, src)
    try:
        sock.sendall(raw)
        reader = sock.makefile("rb")
        status = reader.readline()
        if not status.startswith(b"HTTP/"):  # closed, or not HTTP (a TLS alert)
            return 0, b""
        length = 0
        while (line := reader.readline()) not in (b"\r\n", b""):
            if line.lower().startswith(b"content-length:"):
                length = int(line.split(b":")[1])
        return int(status.split()[1]), reader.read(length)
    except (ConnectionResetError, BrokenPipeError):
        return 0, b""
    finally:
        if own:
            sock.close()


def _connect(port: int, src: str | None = None) -> socket.socket:
    return socket.create_connection(
        ("127.0.0.1", port), timeout=WAIT, source_address=None if src is None else (src, 0)
    )


def _act(obs=None, token: str | None = None, extra: bytes = b"") -> bytes:
    body = json.dumps({"observation": obs or [0.1] * 8}).encode()
    auth = b"" if token is None else b"Authorization: Bearer %s\r\n" % token.encode()
    return (
        b"POST /act HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n%s%s"
        b"Content-Length: %d\r\n\r\n%s" % (auth, extra, len(body), body)
    )


def _closed(sock: socket.socket) -> bool:
    """Whether the server closes ``sock`` (reads what it sends until then, for up to WAIT s)."""
    try:
        while sock.recv(4096):
            pass
        return True
    except ConnectionResetError:
        return True
    except TimeoutError:
        return False


def _rss_kib(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))


@pytest.fixture(scope="module")
def guarded(run_dir, tmp_path_factory):
    """A server with a token and the default limits."""
    with serving(run_dir, tmp_path_factory.mktemp("guarded"), token=TOKEN) as s:
        yield s


def test_a_batch_of_1024_observations_beyond_64_kib_is_answered(guarded, run_dir):
    obs = np.random.default_rng(7).random((1024, 8))  # full precision: ~170 kB of JSON
    assert len(json.dumps({"observations": obs.tolist()})) > 64 << 10
    results = PolicyClient(guarded.url, TOKEN, timeout=WAIT).act_batch(obs)
    _, actor = load_policy(run_dir)
    expected = Policy(actor).act(obs.astype(np.float32), greedy=True)
    assert [r["action"] for r in results] == expected.tolist()


def test_a_non_ascii_authorization_is_a_401_without_a_traceback(guarded):
    auth = "Authorization: Bearer caf\u00e9-\u00fc\u00f1\u00ee\u00e7\u00f8d\u00e9-token\r\n"
    for path in (b"/act", b"/policy"):
        method = b"POST" if path == b"/act" else b"GET"
        body = json.dumps({"observation": [0.1] * 8}).encode() if path == b"/act" else b""
        raw = (
            b"%s %s HTTP/1.1\r\nHost: x\r\n%sContent-Type: application/json\r\n"
            b"Content-Length: %d\r\n\r\n%s"
            % (method, path, auth.encode("latin-1"), len(body), body)
        )
        status, payload = _request(guarded.port, raw)
        assert status == 401 and b"bearer token" in payload, (path, status, payload)
    assert PolicyClient(guarded.url, TOKEN).health()["status"] == "ok"  # still serving
    log = guarded.stderr()
    assert "Traceback" not in log and "Error" not in log, log


def test_docs_and_the_schema_need_the_token_when_one_is_set(guarded):
    for path in (b"/docs", b"/openapi.json", b"/redoc"):
        raw = b"GET %s HTTP/1.1\r\nHost: x\r\n\r\n" % path
        status, _ = _request(guarded.port, raw)
        assert status == 401, (path, status)
        auth = b"GET %s HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer %s\r\n\r\n" % (
            path,
            TOKEN.encode(),
        )
        assert _request(guarded.port, auth)[0] == 200, path


def test_a_server_on_loopback_with_a_token_warns_of_nothing(guarded):
    assert "warning" not in guarded.stderr()


@pytest.fixture(scope="module")
def per_client(run_dir, tmp_path_factory):
    """A server that takes at most 4 connections from one address (and waits long for them)."""
    tmp = tmp_path_factory.mktemp("per_client")
    flags = ("--max-client-connections", "4", "--header-timeout", str(WAIT))
    with serving(run_dir, tmp, *flags) as s:
        yield s


def test_idle_connections_of_one_client_beyond_its_limit_do_not_lock_out_the_others(per_client):
    port = per_client.port
    idle = [_connect(port) for _ in range(4)]
    try:
        extra = [_connect(port) for _ in range(3)]  # beyond the limit: closed, never answered
        for sock in extra:
            assert _request(port, _act(), sock=sock)[0] == 0
            sock.close()
        # another client (another loopback address) is served meanwhile
        assert _request(port, _act(), src="127.0.0.2")[0] == 200
        # the idle ones are real connections: one of them answers when it asks
        assert _request(port, _act(), sock=idle[0])[0] == 200
        # a closed connection frees its slot for the same client
        idle.pop().close()
        for _ in range(WAIT * 10):  # the server sees the close a moment later
            status, _ = _request(port, _act())
            if status == 200:
                break
            time.sleep(0.1)
        assert status == 200
    finally:
        for sock in idle:
            sock.close()


@pytest.fixture(scope="module")
def strict(run_dir, tmp_path_factory):
    """A server with a 1 s header timeout and a 64 KiB body limit."""
    tmp = tmp_path_factory.mktemp("strict")
    flags = ("--header-timeout", "1", "--max-body-bytes", str(64 << 10))
    with serving(run_dir, tmp, *flags) as s:
        yield s


def test_idle_and_half_sent_connections_are_closed_after_the_header_timeout(strict):
    port = strict.port
    idle = _connect(port)  # sends nothing
    head = _connect(port)  # half a request line and a header, then nothing
    head.sendall(b"POST /act HTTP/1.1\r\nHost: x\r\n")
    body = _connect(port)  # headers, then 10 of the 100 bytes of its body
    body.sendall(b"POST /act HTTP/1.1\r\nHost: x\r\nContent-Length: 100\r\n\r\n" + b"{" * 10)
    answered = _connect(port)  # a request, answered, then nothing more
    assert _request(port, _act(), sock=answered)[0] == 200
    for sock in (idle, head, body, answered):
        assert _closed(sock), "still open after the header timeout"
        sock.close()
    # a request within the timeout is still answered
    assert _request(port, _act())[0] == 200


@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="needs Linux /proc")
def test_a_chunked_body_beyond_the_limit_is_a_413_and_is_not_held(strict):
    port = strict.port
    before = _rss_kib(strict.proc.pid)
    sock = _connect(port)
    sock.sendall(
        b"POST /act_batch HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
        b"Transfer-Encoding: chunked\r\n\r\n"
    )
    chunk = b"%x\r\n%s\r\n" % (64 << 10, b" " * (64 << 10))  # JSON whitespace, 64 KiB a chunk
    sent = [0]

    def flood():  # 32 MiB, or until the server stops taking it
        try:
            for _ in range(512):
                sock.sendall(chunk)
                sent[0] += 64 << 10
        except OSError:
            pass

    sender = threading.Thread(target=flood, daemon=True)
    sender.start()
    reader = sock.makefile("rb")
    status = reader.readline()
    sender.join(WAIT)
    sock.close()
    assert status.startswith(b"HTTP/1.1 413"), status
    assert not sender.is_alive()
    grown = _rss_kib(strict.proc.pid) - before
    assert grown < 8 << 10, f"the server grew by {grown} KiB for {sent[0] >> 10} KiB sent"
    # the same with a Content-Length beyond the limit: refused before the body is read
    raw = b"POST /act HTTP/1.1\r\nHost: x\r\nContent-Length: %d\r\n\r\n" % (65 << 10)
    assert _request(port, raw)[0] == 413
    assert _request(port, _act())[0] == 200


def test_sigterm_stops_a_server_holding_half_sent_connections(run_dir, tmp_path):
    with serving(run_dir, tmp_path) as s:
        port = s.port
        half = _connect(port)  # headers, then part of the body
        half.sendall(b"POST /act HTTP/1.1\r\nHost: x\r\nContent-Length: 100\r\n\r\n{")
        big = _connect(port)  # more than 64 KiB of a larger body
        big.sendall(b"POST /act_batch HTTP/1.1\r\nHost: x\r\nContent-Length: 200000\r\n\r\n")
        big.sendall(b" " * (100 << 10))
        idle = _connect(port)
        keep = _connect(port)
        assert _request(port, _act(), sock=keep)[0] == 200
        time.sleep(0.5)  # let the server read what was sent
        s.proc.send_signal(signal.SIGTERM)
        try:
            code = s.proc.wait(WAIT)
        except subprocess.TimeoutExpired:
            raise AssertionError("qmarl serve ignored SIGTERM") from None
        finally:
            for sock in (half, big, idle, keep):
                sock.close()
    assert code == 0, s.stderr()


class _Unread:
    """A transport whose client reads nothing: its buffer is full after the first write."""

    def __init__(self, protocol):
        self.protocol, self.writes, self.reading, self.aborted, self.closing = protocol, 0, 1, 0, 0

    def get_extra_info(self, name, default=None):
        return ("10.0.0.1", 40000) if name in ("peername", "sockname") else default

    def write(self, data) -> None:
        self.writes += 1
        if self.writes == 1:
            self.protocol.pause_writing()

    def pause_reading(self) -> None:
        self.reading = False

    def resume_reading(self) -> None:
        self.reading = True

    def is_closing(self) -> bool:
        return bool(self.closing)

    def can_write_eof(self) -> bool:
        return False

    def close(self) -> None:  # what is buffered would go out first: the client reads nothing
        self.closing = True

    def abort(self) -> None:
        self.aborted = self.closing = True
        self.protocol.connection_lost(None)


def test_a_client_that_reads_no_answers_is_given_up_after_the_header_timeout():
    import asyncio

    from qmarl.serve.connection import Connection
    from qmarl.serve.limits import Limits
    from qmarl.serve.server import _Server, _Slot

    async def app(scope, receive, send):  # an answer in two parts
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"x" * 100, "more_body": True})
        await send({"type": "http.response.body", "body": b"y" * 100})

    async def go():
        server = _Server(app, Limits(header_timeout=0.05), None)
        assert server.admit("10.0.0.1") is None
        conn = Connection(server, _Slot(server, "10.0.0.1"))
        transport = _Unread(conn)
        conn.connection_made(transport)
        conn.data_received(b"GET /big HTTP/1.1\r\nHost: x\r\n\r\n")
        for _ in range(WAIT * 100):  # the answer's first part is written, then it waits
            if transport.aborted:
                break
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.01)
        return server, conn, transport

    server, conn, transport = asyncio.run(go())
    assert transport.writes == 1 and transport.reading is False  # nothing more read from it
    assert transport.aborted, "a client that reads nothing holds its connection"
    assert server.open == 0 and conn.exchange is None  # its slot is free, the app is done


def _self_signed(tmp: Path) -> tuple[Path, Path]:
    """A certificate for 127.0.0.1 and its key, made with the openssl command line."""
    openssl = shutil.which("openssl")
    if openssl is None:
        pytest.skip("needs the openssl command line to make a test certificate")
    cert, key = tmp / "cert.pem", tmp / "key.pem"
    subprocess.run(
        [openssl, "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2"]
        + ["-keyout", str(key), "-out", str(cert), "-subj", "/CN=127.0.0.1"]
        + ["-addext", "subjectAltName=IP:127.0.0.1"],
        check=True,
        capture_output=True,
        timeout=WAIT,
    )
    return cert, key


def test_tls_carries_the_token_and_plain_http_is_not_answered(run_dir, tmp_path):
    cert, key = _self_signed(tmp_path)
    flags = ("--tls-cert", str(cert), "--tls-key", str(key), "--header-timeout", "2")
    with serving(run_dir, tmp_path, *flags, token=TOKEN, scheme="https", cafile=str(cert)) as s:
        silent = _connect(s.port)  # opens TCP, never starts its TLS handshake
        client = PolicyClient(s.url, TOKEN, timeout=WAIT, cafile=str(cert))
        assert client.act([0.1] * 8)["action"] in range(client.policy()["actions"])
        with pytest.raises(QmarlError, match="HTTP 401"):
            PolicyClient(s.url, None, timeout=WAIT, cafile=str(cert)).act([0.1] * 8)
        with pytest.raises(QmarlError, match="CERTIFICATE_VERIFY_FAILED"):  # not its cert
            PolicyClient(s.url, TOKEN, timeout=WAIT).health()
        assert _request(s.port, _act(token=TOKEN))[0] != 200  # no answer in clear text
        ctx = ssl.create_default_context(cafile=str(cert))
        with ctx.wrap_socket(_connect(s.port), server_hostname="127.0.0.1") as tls:
            assert _request(s.port, _act(token=TOKEN), sock=tls)[0] == 200
        assert _closed(silent), "a connection without a handshake stays open"
        silent.close()
        assert "warning" not in s.stderr()


def _refused(*args: str) -> list[str]:
    """``qmarl serve ARGS`` that must stop with exit code 2: its stderr lines (it must not serve:
    one that does is stopped after WAIT seconds and the test fails)."""
    cmd = [sys.executable, "-m", "qmarl", "serve", *args, "--port", str(free_port())]
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=WAIT)
    except subprocess.TimeoutExpired:
        raise AssertionError(f"served instead of refusing: {args}") from None
    assert r.returncode == 2, (args, r.returncode, r.stderr)
    return r.stderr.strip().splitlines()


def test_bad_tls_files_are_a_one_line_error(run_dir, tmp_path):
    junk = tmp_path / "junk.pem"
    junk.write_text("not a certificate\n")
    cases = [
        (["--tls-cert", str(junk)], "--tls-cert and --tls-key go together"),
        (["--tls-cert", str(junk), "--tls-key", str(junk)], "cannot load"),
        (["--tls-cert", str(tmp_path / "none.pem"), "--tls-key", str(junk)], "not found"),
    ]
    for flags, message in cases:
        err = _refused(str(run_dir), *flags)
        assert len(err) == 1 and message in err[0], err


def test_a_public_host_without_a_token_or_tls_is_warned_of(tmp_path):
    token = tmp_path / "token"
    token.write_text(TOKEN + "\n")
    missing = str(tmp_path / "no-such-run")  # stops before serving: nothing is bound
    for flags, warning in [
        (["--host", "0.0.0.0"], "anyone who can reach"),
        (["--host", "0.0.0.0", "--token-file", str(token)], "in clear text"),
    ]:
        err = _refused(missing, *flags)
        assert len(err) == 2 and err[0].startswith("qmarl serve: warning: ") and warning in err[0]
        assert "no-such-run" in err[1], err
    assert "warning" not in "".join(_refused(missing, "--host", "127.0.0.1"))  # loopback


def test_a_short_token_is_refused_in_one_line(run_dir, tmp_path):
    short = tmp_path / "short"
    short.write_text("abc123\n")
    err = _refused(str(run_dir), "--token-file", str(short))
    assert len(err) == 1 and "at least 16 characters" in err[0], err


def test_limits_out_of_range_are_one_line_errors(run_dir):
    for flag, bad in [
        ("--header-timeout", "0"),
        ("--max-body-bytes", "0"),
        ("--max-client-connections", "0"),
        ("--max-connections", "0"),
        ("--shutdown-timeout", "-1"),
    ]:
        err = _refused(str(run_dir), flag, bad)
        assert len(err) == 1 and flag in err[0], err


class _Recorder(http.server.BaseHTTPRequestHandler):
    """Records each request's headers; answers 200 with a JSON body."""

    seen: list = []

    def _answer(self):
        self.seen.append(dict(self.headers))
        length = int(self.headers.get("Content-Length", 0))
        self.rfile.read(length)
        body = b'{"status": "ok", "results": []}'
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    do_GET = do_POST = _answer

    def log_message(self, *args):
        pass


def _redirector(target: str):
    class Redirect(http.server.BaseHTTPRequestHandler):
        def _answer(self):
            self.rfile.read(int(self.headers.get("Content-Length", 0)))
            self.send_response(307)
            self.send_header("Location", target + self.path)
            self.send_header("Content-Length", "0")
            self.end_headers()

        do_GET = do_POST = _answer

        def log_message(self, *args):
            pass

    return Redirect


@contextmanager
def _http_server(handler):
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()


def test_the_client_does_not_follow_a_redirect_with_its_token():
    _Recorder.seen = []
    with _http_server(_Recorder) as target, _http_server(_redirector(target)) as redirect:
        client = PolicyClient(redirect, TOKEN, timeout=WAIT)
        for call in (client.health, client.policy, lambda: client.act([0.1] * 8)):
            with pytest.raises(QmarlError, match="redirect"):
                call()
        assert _Recorder.seen == []  # nothing reached the other server, token or not
        # the target itself answers: the recorder works
        PolicyClient(target, TOKEN, timeout=WAIT).health()
    assert _Recorder.seen and _Recorder.seen[0]["Authorization"] == f"Bearer {TOKEN}"


def test_remote_evaluation_over_tls_trusts_the_given_certificate(run_dir, tmp_path):
    # qmarl evaluate --policy-url https://... --tls-ca CERT: every action from the server,
    # over TLS, verified against the server's own (self-signed) certificate
    cert, key = _self_signed(tmp_path)
    flags = ("--tls-cert", str(cert), "--tls-key", str(key))
    with serving(run_dir, tmp_path, *flags, token=TOKEN, scheme="https", cafile=str(cert)) as s:
        client = PolicyClient(s.url, TOKEN, timeout=WAIT, cafile=str(cert))
        before = client.health()["requests"]
        cmd = [sys.executable, "-m", "qmarl", "evaluate", str(run_dir), "--episodes", "1"]
        cmd += ["--policy-url", s.url, "--token-file", str(run_dir.parent / "token"), "--json"]
        untrusted = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        assert untrusted.returncode == 2 and "CERTIFICATE_VERIFY_FAILED" in untrusted.stderr
        r = subprocess.run(
            [*cmd, "--tls-ca", str(cert)], capture_output=True, text=True, timeout=300
        )
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout)["policy"] == s.url
        assert client.health()["requests"] - before == 2  # one per round (2 rounds, tiny_train)
