"""VDA 5050 over MQTT: the factory's AMRs as vehicles (factory3d.vda5050), the policy as master
control (qmarl.vda5050), wired by ``qmarl evaluate --vda5050``.

What is checked: every message kind sent validates against the vendored official schemas (and
broken ones do not); the twin turns orders into the factory's errands and bad messages into
VDA 5050 errors without raising; the master control rebuilds the observations the factory
gives its learner, bit for bit; whole evaluations through an in-memory bus, the embedded amqtt
broker and (where installed) mosquitto equal the in-process evaluation; a vehicle whose
connection breaks is announced by its last will; the link model is seeded and its fallback is
what the twin drives.
"""

from __future__ import annotations

import asyncio
import copy
import json
import os
import shutil
import socket
import subprocess
import time

import numpy as np
import pytest
from cli_helpers import tiny_train

import factory3d
from factory3d.vda5050 import messages as M
from factory3d.vda5050.graph import RouteGraph
from qmarl.cli import main
from qmarl.vda5050 import EmbeddedBroker, MasterControl, MqttMaster


@pytest.fixture(autouse=True)
def _no_cache(monkeypatch):
    monkeypatch.setenv("QMARL_PHYSICS_CACHE", "off")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("vda") / "run"
    args = tiny_train("proposed", out, "--drive", "abstract")
    args[args.index("--episode-rounds") + 1] = "3"
    assert main(args) == 0
    return str(out)


def _env(n=4, rounds=3, **kw):
    return factory3d.make_env(
        "lcd_factory", drive="abstract", n_amrs=n, episode_rounds=rounds, **kw
    )


def _pair(env, act=None, link=None):
    """A twin of ``env`` and a master control with the policy ``act`` (default: action 5)."""
    twin = factory3d.FleetTwin(env, factory3d.Link.parse(link), validate_outgoing=True)
    master = MasterControl(
        {twin.manufacturer: twin.serials},
        act or (lambda obs: np.full(len(obs), 5)),
        factory3d.MasterCodec.of_env(env, validate_outgoing=True),
    )
    return twin, master


def _orders(master, outgoing):
    """The orders ``master`` answers to the vehicles' messages ``outgoing`` (without its
    ``stateRequest``s to vehicles it sees come online)."""
    return [
        x
        for o in outgoing
        for x in master.handle(o.topic, M.encode(o.message))
        if x[0].endswith("/order")
    ]


# -- schemas ---------------------------------------------------------------------------------------
def test_every_message_kind_sent_validates_and_broken_ones_do_not():
    env = _env()
    twin, master = _pair(env)
    sent = twin.connect_messages(0) + twin.reset(seed=1)
    kinds = {o.topic.rsplit("/", 1)[1]: o.message for o in sent}
    codec = master.codec
    _, order = codec.order(twin.manufacturer, "amr0", 0, "e0r0", (1, 1, 1))
    _, instant = codec.instant_actions(twin.manufacturer, "amr0", [("a1", "startPause", {})])
    kinds |= {"order": order, "instantActions": instant}
    assert set(kinds) == {"connection", "factsheet", "state", "order", "instantActions"}
    for kind, message in kinds.items():
        assert M.validate(kind, message) is message
        # round trip through the wire format
        assert M.decode(kind, M.encode(message)) == message
    broken = copy.deepcopy(kinds["state"])
    broken["operatingMode"] = "TURBO"
    with pytest.raises(M.MessageError, match="operatingMode"):
        M.validate("state", broken)
    broken = copy.deepcopy(kinds["order"])
    del broken["nodes"][0]["sequenceId"]
    with pytest.raises(M.MessageError, match="nodes/0"):
        M.validate("order", broken)
    with pytest.raises(M.MessageError, match="connectionState"):
        M.validate("connection", kinds["connection"] | {"connectionState": "MAYBE"})
    with pytest.raises(M.MessageError, match="not JSON"):
        M.decode("order", b"{nope")


def test_the_twin_reports_the_factory_as_the_vehicles_see_it():
    env = factory3d.make_env("lcd_factory", drive="planar", n_amrs=3, episode_rounds=2)
    twin, _ = _pair(env)
    states = [o.message for o in twin.reset(seed=4)]
    assert [s["serialNumber"] for s in states] == ["amr0", "amr1", "amr2"]
    for k, s in enumerate(states):
        assert s["loads"][0]["weight"] == env.c_amr[k]
        assert s["lastNodeId"] == f"bay{k}" and s["driving"] is False
        pos = s["agvPosition"]  # the physics plan has geometry: the bay's position
        np.testing.assert_allclose([pos["x"], pos["y"]], env.scenario.spawns[k].pos[:2])
    graph = RouteGraph.of_env(env)
    body = graph.order_body(1, 0, 1, 1)
    assert [n["nodeId"] for n in body["nodes"]] == ["bay1", "qc", "defect", "W1", "bay1"]
    assert all("nodePosition" in n for n in body["nodes"])
    assert [e["edgeId"] for e in body["edges"]] == [
        "bay1->qc",
        "qc->defect",
        "defect->W1",
        "W1->bay1",
    ]
    env.close()


def test_orders_round_trip_to_the_factory_errand_for_every_action():
    env = _env(n=2)
    graph = RouteGraph.of_env(env)
    codec = factory3d.MasterCodec.of_env(env)
    for a in range(env.n_actions):
        i, p, q = codec.decision(a)
        assert env.encode_action(i, p, q) == a
        order = {"orderId": "x", **graph.order_body(1, i, p, q)}
        assert graph.errand(1, order) == (i, p, q)


# -- the twin executing orders, and bad messages -----------------------------------------------------
def test_one_round_of_orders_drives_the_factory_as_its_step_would():
    env, ref = _env(), _env()
    twin, master = _pair(env, act=lambda obs: np.arange(len(obs)) % env.n_actions)
    out = [o for k in range(env.n) for o in twin.connect_messages(k)] + twin.reset(seed=9)
    ref.reset(seed=9)
    orders = _orders(master, out)
    assert len(orders) == env.n
    replies = [r for topic, order in orders for r in twin.handle(topic, M.encode(order))]
    _, rewards, *_ = ref.step({a: k % ref.n_actions for k, a in enumerate(ref.possible_agents)})
    assert twin.rewards == [rewards["amr_0"]]
    states = [r.message for r in replies if r.topic.endswith("/state")]
    assert [s["loads"][0]["weight"] for s in states] == list(ref.c_amr)
    assert orders[0][1]["timestamp"] == out[-1].message["timestamp"]  # the state's clock
    assert states[0]["timestamp"] > orders[0][1]["timestamp"]  # a round later
    done = [a["actionStatus"] for a in states[0]["actionStates"]]
    assert done and set(done) == {"FINISHED"}
    assert twin.stats.orders == env.n and twin.stats.rejected == 0


def _round_open(n=2):
    env = _env(n=n)
    twin, master = _pair(env)
    out = [o for k in range(n) for o in twin.connect_messages(k)] + twin.reset(seed=2)
    orders = _orders(master, out)
    return env, twin, master, orders


def _errors(replies):
    return [e for r in replies if r.topic.endswith("/state") for e in r.message["errors"]]


def test_bad_orders_become_vda5050_errors_and_never_raise(caplog):
    env, twin, _, orders = _round_open()
    topic, order = orders[0]
    cases = {
        "validationError": b"not json at all",
        "noRouteError": M.encode(
            order
            | {
                "headerId": 10,
                "nodes": [order["nodes"][0] | {"nodeId": "mars"}] + order["nodes"][1:],
            }
        ),
        "orderError": M.encode(order | {"headerId": 11, "nodes": order["nodes"][:1], "edges": []}),
    }
    for error_type, payload in cases.items():
        replies = twin.handle(topic, payload)
        errs = _errors(replies)
        assert [e["errorType"] for e in errs][-1] == error_type, errs
        assert not twin.rewards  # nothing driven
    # a valid one now; then the same headerId again is stale
    twin.handle(topic, M.encode(order | {"headerId": 50}))
    stale = _errors(twin.handle(topic, M.encode(order | {"headerId": 50})))
    assert "stale headerId" in stale[-1]["errorDescription"]
    # a new order with a lower headerId is a master control that started again: followed
    restarted = twin.handle(topic, M.encode(order | {"headerId": 0, "orderId": "again"}))
    assert _errors(restarted)[-1]["errorType"] == "orderUpdateError"  # (this round has its order)
    # unknown vehicles and foreign topics: a log line, nothing sent, nothing raised
    assert twin.handle(topic.replace("amr0", "amr99"), M.encode(order)) == []
    assert twin.handle("some/other/topic", b"{}") == []
    assert "unknown vehicle" in caplog.text
    # the round still completes with the other vehicle's order
    twin.handle(*orders[1][:1], M.encode(orders[1][1]))
    assert len(twin.rewards) == 1 and twin.stats.rejected >= 4


def test_the_master_control_rejects_bad_states_without_raising(caplog):
    env = _env(n=2)
    twin, master = _pair(env)
    out = twin.connect_messages(0) + twin.reset(seed=2)
    state = next(o for o in out if o.topic.endswith("amr0/state"))
    assert master.handle(state.topic, b"[1, 2") == []
    assert master.handle(state.topic.replace("amr0", "amr7"), M.encode(state.message)) == []
    broken = copy.deepcopy(state.message)
    broken["information"] = []
    broken["headerId"] += 1
    assert master.handle(state.topic, M.encode(broken)) == []
    assert master.rejected == 3
    master.handle(state.topic, M.encode(state.message | {"headerId": 7}))
    master.handle(state.topic, M.encode(state.message | {"headerId": 7}))  # again: stale
    assert master.rejected == 4 and "stale headerId" in caplog.text


def test_pause_holds_the_round_and_cancel_makes_the_vehicle_wait():
    env, twin, master, orders = _round_open()
    codec = master.codec
    topic, pause = codec.instant_actions(twin.manufacturer, "amr0", [("p", "startPause", {})])
    replies = twin.handle(topic, M.encode(pause))
    assert replies[-1].message["paused"] is True
    for t, order in orders:
        twin.handle(t, M.encode(order))
    assert not twin.rewards  # held by the pause
    _, go = codec.instant_actions(twin.manufacturer, "amr0", [("g", "stopPause", {})])
    twin.handle(topic, M.encode(go))
    assert len(twin.rewards) == 1
    _, cancel = codec.instant_actions(twin.manufacturer, "amr1", [("c", "cancelOrder", {})])
    _, odd = codec.instant_actions(twin.manufacturer, "amr1", [("x", "fly", {})])
    t1 = topic.replace("amr0", "amr1")
    twin.handle(t1, M.encode(cancel))
    errs = _errors(twin.handle(t1, M.encode(odd)))
    assert errs[-1]["errorType"] == "unsupportedActionError"


# -- whole evaluations --------------------------------------------------------------------------------
def _in_process(run_dir, capsys, *extra):
    assert main(["evaluate", run_dir, "--episodes", "2", "--seed", "3", "--json", *extra]) == 0
    return json.loads(capsys.readouterr().out)


def test_the_master_rebuilds_the_observations_bit_for_bit(run_dir):
    from qmarl.cli.vda5050 import evaluate_vda5050

    env = _env(n=6, rounds=3)
    seen = []
    twin, master = _pair(env, act=lambda obs: seen.append(obs) or np.zeros(len(obs), int))
    out = [o for k in range(env.n) for o in twin.connect_messages(k)]
    obs, _ = env.reset(seed=11)
    out += twin.reset(seed=11)
    for o in out:
        master.handle(o.topic, M.encode(o.message))
    assert seen[0].dtype == np.float32
    np.testing.assert_array_equal(seen[0], np.stack([obs[a] for a in env.possible_agents]))
    from qmarl.cli.evaluate import evaluate_run

    result = evaluate_vda5050(run_dir, 2, 3, bus="memory")
    assert result["vda5050"]["counts"]["greedy"]["orders"] == 2 * 3 * 6
    assert result["by_mode"] == evaluate_run(run_dir, 2, 3, progress=False)["by_mode"]
    trusted = evaluate_vda5050(run_dir, 2, 3, bus="memory", validate=False)
    assert trusted["by_mode"] == result["by_mode"]


def test_evaluation_through_the_embedded_broker_equals_in_process(run_dir, capsys):
    ref = _in_process(run_dir, capsys)
    got = _in_process(run_dir, capsys, "--vda5050")
    assert got["by_mode"] == ref["by_mode"] and got["metrics"] == ref["metrics"]
    assert {k: v for k, v in got.items() if k != "vda5050"} == ref
    counts = got["vda5050"]["counts"]["sampled"]
    assert counts["orders"] == 2 * 3 * 6 and counts["rejected"] == 0
    assert counts["master_messages"] == counts["orders"] + 6  # + one stateRequest a vehicle


def _mosquitto() -> str | None:
    """The mosquitto broker's executable (Debian puts it in /usr/sbin)."""
    return shutil.which("mosquitto") or shutil.which("mosquitto", path="/usr/sbin:/usr/local/sbin")


@pytest.mark.skipif(
    _mosquitto() is None, reason="mosquitto is not installed (apt install mosquitto)"
)
def test_evaluation_through_mosquitto_equals_in_process(run_dir, capsys, tmp_path):
    from qmarl.vda5050.broker import free_port

    port = free_port()
    conf = tmp_path / "mosquitto.conf"
    conf.write_text(f"listener {port} 127.0.0.1\nallow_anonymous true\n")
    proc = subprocess.Popen([_mosquitto(), "-c", str(conf)], stderr=subprocess.DEVNULL)
    try:
        for _ in range(600):  # until it listens (at most 30 s)
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.05)
        ref = _in_process(run_dir, capsys)
        got = _in_process(run_dir, capsys, "--vda5050", f"mqtt://127.0.0.1:{port}")
    finally:
        proc.terminate()
        proc.wait()
    assert got["by_mode"] == ref["by_mode"]
    assert got["vda5050"]["broker"] == f"mqtt://127.0.0.1:{port}"


@pytest.mark.skipif(
    _mosquitto() is None, reason="mosquitto is not installed (apt install mosquitto)"
)
def test_a_broker_with_passwords_takes_the_right_one_and_refuses_others(run_dir, capsys, tmp_path):
    from qmarl.vda5050.broker import free_port

    passwd = shutil.which("mosquitto_passwd")
    if passwd is None:
        pytest.skip("mosquitto_passwd is not installed")
    subprocess.run([passwd, "-c", "-b", str(tmp_path / "pw"), "fleet", "s3cret"], check=True)
    port = free_port()
    conf = tmp_path / "mosquitto.conf"
    conf.write_text(
        f"listener {port} 127.0.0.1\nallow_anonymous false\npassword_file {tmp_path / 'pw'}\n"
        # started as root, mosquitto drops to its own user, which cannot read pytest's tmp dir
        + ("user root\n" if hasattr(os, "geteuid") and os.geteuid() == 0 else "")
    )
    proc = subprocess.Popen([_mosquitto(), "-c", str(conf)], stderr=subprocess.DEVNULL)
    try:
        for _ in range(600):  # until it listens (at most 30 s)
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.05)
        base = ["evaluate", run_dir, "--episodes", "1", "--mode", "greedy", "--json", "--vda5050"]
        assert main(base + [f"mqtt://fleet:s3cret@127.0.0.1:{port}"]) == 0
        got = json.loads(capsys.readouterr().out)
        assert main(base + [f"mqtt://fleet:wrong@127.0.0.1:{port}"]) == 2
        err = capsys.readouterr().err
    finally:
        proc.terminate()
        proc.wait()
    assert got["vda5050"]["broker"] == f"mqtt://fleet:***@127.0.0.1:{port}"  # never the password
    assert got["vda5050"]["counts"]["greedy"]["orders"] == 3 * 6
    assert "rejected" in err and "wrong" not in err and len(err.strip().splitlines()) == 1


@pytest.mark.skipif(
    _mosquitto() is None or shutil.which("openssl") is None,
    reason="mosquitto or openssl is not installed",
)
def test_a_tls_broker_is_reached_with_its_ca_and_refused_without(run_dir, capsys, tmp_path):
    from qmarl.vda5050.broker import free_port

    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2"]
        + ["-keyout", str(key), "-out", str(cert), "-subj", "/CN=127.0.0.1"]
        + ["-addext", "subjectAltName=IP:127.0.0.1"],
        check=True,
        capture_output=True,
    )
    port = free_port()
    conf = tmp_path / "mosquitto.conf"
    conf.write_text(
        f"listener {port} 127.0.0.1\nallow_anonymous true\ncertfile {cert}\nkeyfile {key}\n"
        + ("user root\n" if hasattr(os, "geteuid") and os.geteuid() == 0 else "")
    )
    proc = subprocess.Popen([_mosquitto(), "-c", str(conf)], stderr=subprocess.DEVNULL)
    try:
        for _ in range(600):  # until it listens (at most 30 s)
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.05)
        url = f"mqtts://127.0.0.1:{port}"
        base = ["evaluate", run_dir, "--episodes", "1", "--mode", "greedy", "--json", "--vda5050"]
        assert main(base + [url, "--mqtt-ca", str(cert)]) == 0
        got = json.loads(capsys.readouterr().out)
        assert main(base + [url]) == 2  # the system's CAs do not know this certificate
        err = capsys.readouterr().err
    finally:
        proc.terminate()
        proc.wait()
    assert got["vda5050"]["counts"]["greedy"]["orders"] == 3 * 6
    assert "CERTIFICATE_VERIFY_FAILED" in err and len(err.strip().splitlines()) == 1


def _connect_packet(client_id: str, will_topic: str, will: bytes) -> bytes:
    """An MQTT 3.1.1 CONNECT with a retained QoS 1 last will (built by hand, so the test can
    drop the TCP connection without a DISCONNECT, as a crashed vehicle would)."""

    def s(b: bytes) -> bytes:
        return len(b).to_bytes(2, "big") + b

    body = s(b"MQTT") + bytes([4, 0x2E]) + (60).to_bytes(2, "big")
    body += s(client_id.encode()) + s(will_topic.encode()) + s(will)
    n, length = len(body), b""
    while True:
        n, digit = divmod(n, 128)
        length += bytes([digit | (0x80 if n else 0)])
        if not n:
            break
    return b"\x10" + length + body


def test_a_vehicle_that_drops_is_announced_by_its_last_will():
    env = _env(n=2)
    twin, master = _pair(env)

    async def scenario():
        async with EmbeddedBroker() as url:
            mqtt_master = MqttMaster(master, url)
            await mqtt_master.connect()
            host, port = url.removeprefix("mqtt://").split(":")
            will = twin.last_will(1)
            reader, writer = await asyncio.open_connection(host, int(port))
            writer.write(_connect_packet("amr1", will.topic, M.encode(will.message)))
            await writer.drain()
            assert (await reader.readexactly(4))[:1] == b"\x20"  # CONNACK
            writer.transport.abort()  # no DISCONNECT: the broker sends the will
            for _ in range(1500):  # until the will arrives (at most 30 s)
                if master.fleets[twin.manufacturer].online.get("amr1") is False:
                    break
                await asyncio.sleep(0.02)
            await mqtt_master.close()

    asyncio.run(scenario())
    assert master.fleets[twin.manufacturer].online["amr1"] is False
    # the master no longer waits for it: amr0's state alone opens the round
    out = twin.connect_messages(0) + twin.reset(seed=1)
    orders = [x for o in out if "amr0" in o.topic for x in _orders(master, [o])]
    assert [t.split("/")[3] for t, _ in orders] == ["amr0"]
    # and the twin drives a disconnected vehicle on its fallback
    twin.disconnected(1)
    twin.handle(orders[0][0], M.encode(orders[0][1]))
    assert len(twin.rewards) == 1 and twin.stats.fallbacks == 1


# -- the link model --------------------------------------------------------------------------------
def test_link_parsing_defaults_and_errors():
    link = factory3d.Link.parse("latency=50ms,jitter=20ms,loss=0.05")
    assert (link.latency, link.jitter, link.loss) == (0.05, 0.02, 0.05)
    assert (link.deadline, link.fallback) == (0.2, "repeat")  # the stated defaults
    assert factory3d.Link.parse(None).perfect and factory3d.Link.parse("none").perfect
    assert factory3d.Link.parse("deadline=1s,fallback=rule,seed=3").deadline == 1.0
    for bad in ("latency=fast", "speed=3", "loss=2", "fallback=pray", "latency"):
        with pytest.raises(factory3d.LinkError):
            factory3d.Link.parse(bad)


def test_link_draws_are_seeded_and_match_their_rates():
    link = factory3d.Link.parse("latency=60ms,jitter=30ms,loss=0.05")
    a = np.concatenate([link.on_time(s, t, 6) for s in range(50) for t in range(30)])
    b = np.concatenate([link.on_time(s, t, 6) for s in range(50) for t in range(30)])
    assert (a == b).all()
    # P(on time) = (1 - loss)^2 P(N(120, 30 sqrt 2) <= 200 ms) = 0.9025 * Phi(1.886) = 0.9025 * 0.9704
    assert abs(a.mean() - 0.9025 * 0.9704) < 0.015
    assert factory3d.Link.parse("loss=1").on_time(0, 0, 6).sum() == 0


def test_a_lost_order_is_replaced_by_the_fallback(run_dir):
    from qmarl.cli.vda5050 import evaluate_vda5050

    lost = evaluate_vda5050(run_dir, 2, 3, link="loss=1,fallback=rule", bus="memory")
    c = lost["vda5050"]["counts"]["greedy"]
    assert c["orders"] == 0 and c["late_or_lost"] == c["fallbacks"] == 2 * 3 * 6
    # the on-board rule's play, computed directly on the factory
    env = _env(n=6, rounds=3)
    totals = []
    for e in range(2):
        env.reset(seed=7_000_003 + 3 * 1009 + e)
        total = 0.0
        while env.agents:
            i = int(np.argmin(env.c_wh / env.c_wh_max))
            acts = {}
            for k, a in enumerate(env.possible_agents):
                fits = np.flatnonzero(env.levels <= env.c_amr[k])
                acts[a] = env.encode_action(i, int(fits[-1]) if len(fits) else 0, 0)
            _, r, *_ = env.step(acts)
            total += r["amr_0"]
        totals.append(total)
    assert lost["by_mode"]["greedy"]["total_reward"]["mean"] == pytest.approx(np.mean(totals))
    perfect = evaluate_vda5050(run_dir, 2, 3, bus="memory")
    late = evaluate_vda5050(run_dir, 2, 3, link="latency=150ms,jitter=40ms", bus="memory")
    assert late["vda5050"]["counts"]["greedy"]["late_or_lost"] > 0
    assert perfect["vda5050"]["counts"]["greedy"]["late_or_lost"] == 0
    again = evaluate_vda5050(run_dir, 2, 3, link="latency=150ms,jitter=40ms", bus="memory")
    assert again["by_mode"] == late["by_mode"]  # seeded


def test_the_master_control_can_ask_the_policy_server(run_dir, capsys, tmp_path):
    import sys

    from qmarl.vda5050.broker import free_port

    port = free_port()
    (tmp_path / "token").write_text("a-token-for-the-master-control\n")
    cmd = [sys.executable, "-m", "qmarl", "serve", run_dir, "--port", str(port)]
    proc = subprocess.Popen(
        cmd + ["--token-file", str(tmp_path / "token")],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        for _ in range(1200):  # the server imports torch and builds the factory first
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            assert proc.poll() is None, proc.stderr.read()
            time.sleep(0.1)
        ref = _in_process(run_dir, capsys, "--mode", "greedy")
        got = _in_process(
            run_dir,
            capsys,
            "--vda5050",
            "--policy-url",
            f"http://127.0.0.1:{port}",
            "--token-file",
            str(tmp_path / "token"),
        )
    finally:
        proc.terminate()
        proc.wait(10)
    assert got["policy"] == f"http://127.0.0.1:{port}" and got["modes"] == ["greedy"]
    assert got["by_mode"]["greedy"] == ref["by_mode"]["greedy"]


def test_each_side_runs_alone_for_a_real_fleet_manager_or_real_vehicles(run_dir):
    """The vehicles (``qmarl vda5050 vehicles``) and the master control
    (``... master``) as separate programs on one broker play the in-process greedy episode."""
    from qmarl.cli.vda5050 import run_master, run_vehicles
    from qmarl.run.evaluate import EVAL_SEED_OFFSET, evaluate_policy, load_policy

    async def both():
        async with EmbeddedBroker() as url:
            stop = asyncio.Event()
            master = asyncio.create_task(run_master(run_dir, url, stop=stop))
            try:
                return await run_vehicles(
                    "lcd_factory", url, 1, EVAL_SEED_OFFSET + 3 * 1009, n_amrs=6, round_timeout=120
                )
            finally:
                stop.set()
                await master

    got = asyncio.run(both())
    _, actor = load_policy(run_dir)
    ref = evaluate_policy(actor, lambda: _env(n=6, rounds=30), 1, 3, greedy=True)
    assert got[0] == ref[0]


def test_a_batching_master_control_decides_many_factories_in_one_call():
    from qmarl.cli.vda5050 import play_memory

    def play(batch: bool):
        calls = []
        twins = [factory3d.FleetTwin(_env(n=3), manufacturer=f"factory{j}") for j in range(3)]

        def act(obs):  # a deterministic policy of the observation
            calls.append(len(obs))
            return (obs[:, -3] * 1000).astype(int) % twins[0].env.n_actions

        master = MasterControl(
            {t.manufacturer: t.serials for t in twins},
            act,
            factory3d.MasterCodec.of_env(twins[0].env),
            batch=batch,
        )
        return play_memory(twins, master, [5, 6]), calls

    one_by_one, calls = play(False)
    batched, batched_calls = play(True)
    assert batched == one_by_one
    assert calls == [3] * 3 * 3 * 2  # 3 factories, 3 rounds, 2 episodes
    assert batched_calls == [9] * 3 * 2


def test_bad_command_lines_are_one_line_errors(run_dir, capsys):
    for extra, text in (
        (["--link", "latency=fast"], "not a number"),
        (["--vda5050", "http://example.org"], "give mqtt://"),
        (["--vda5050", "--noise", "nisq"], "does not combine with --noise"),
    ):
        assert main(["evaluate", run_dir, "--episodes", "1", *extra]) == 2
        err = capsys.readouterr().err
        assert text in err and len(err.strip().splitlines()) == 1, err
    assert main(["vda5050", "vehicles", "--broker", "tcp://nowhere"]) == 2
    assert "--broker 'tcp://nowhere': give mqtt://" in capsys.readouterr().err
    assert main(["vda5050", "master", run_dir, "--broker", "tcp://nowhere"]) == 2
    assert "qmarl vda5050: error: --broker" in capsys.readouterr().err


def test_the_physics_factory_plays_the_same_over_vda5050():
    """The planar drive: orders with node positions, MuJoCo rounds, the same episode as the
    factory's own loop with the same decisions."""
    from qmarl.cli.vda5050 import play_memory

    def make():
        return factory3d.make_env("lcd_factory", drive="planar", n_amrs=3, episode_rounds=2)

    def act(obs):  # a deterministic policy of the observation
        return (obs[:, -3] * 1000).astype(int) % 8

    env = make()
    twin, master = _pair(env, act=act)
    got = play_memory([twin], master, [21])[0][0]
    ref = make()
    obs, _ = ref.reset(seed=21)
    total = 0.0
    while ref.agents:
        actions = act(np.stack([obs[a] for a in ref.possible_agents]))
        obs, r, _, _, infos = ref.step(
            dict(zip(ref.possible_agents, actions.tolist(), strict=True))
        )
        total += r["amr_0"]
    episode = infos["amr_0"]["factory"]["episode"]
    assert got["total_reward"] == total
    assert got["processing_time"] == episode["processing_time"] > 0
    assert twin.clock > 0  # simulated seconds of the MuJoCo rounds
    env.close()
    ref.close()
