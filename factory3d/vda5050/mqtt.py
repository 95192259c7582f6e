"""The twin's vehicles on an MQTT broker: one ``amqtt`` client per AMR.

Each vehicle connects with its last will (``connection`` CONNECTIONBROKEN, retained, QoS 1),
publishes ``connection`` ONLINE and its ``factsheet`` (both retained), subscribes to its
``order`` and ``instantActions`` topics and hands every message to the :class:`FleetTwin`,
publishing what the twin answers from the vehicle the topic names. ``url`` is
``mqtt://[user:password@]host:port`` (``mqtts://`` with ``cafile`` for TLS), as amqtt takes it.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time

from factory3d.vda5050 import messages as M
from factory3d.vda5050.twin import FleetTwin, Outgoing

__all__ = ["MqttVehicles"]

log = logging.getLogger("factory3d.vda5050")


class MqttVehicles:
    """The vehicles of ``twin`` as MQTT clients of the broker at ``url``.

    ``round_timeout`` (wall seconds) is how long a round may wait for orders before the
    vehicles without one follow their fallback (:meth:`FleetTwin.expire`): a guard against a
    master control that is gone, not part of the link model.
    """

    def __init__(
        self,
        twin: FleetTwin,
        url: str,
        qos: int = 0,
        cafile: str | None = None,
        round_timeout: float = 30.0,
    ):
        self.twin, self.url, self.qos, self.cafile = twin, url, qos, cafile
        self.round_timeout = round_timeout
        self.clients: list = []
        self._tasks: list[asyncio.Task] = []
        self._progress = asyncio.Event()
        self.received = 0
        self.sent = 0
        self.latencies: list[float] = []
        """wall seconds from a vehicle's ``state`` opening a round to its ``order`` arriving"""
        self._state_sent: dict[str, float] = {}

    async def connect(self) -> None:
        from amqtt.client import MQTTClient

        tw = self.twin
        for k, serial in enumerate(tw.serials):
            will = tw.last_will(k)
            client = MQTTClient(
                client_id=f"{tw.manufacturer}-{serial}",
                config={
                    "will": {
                        "topic": will.topic,
                        "message": json.dumps(will.message),
                        "qos": 1,
                        "retain": True,
                    },
                    "auto_reconnect": False,
                    "keep_alive": 60,
                    "default_qos": self.qos,
                },
            )
            await client.connect(self.url, cafile=self.cafile)
            self.clients.append(client)
            await client.subscribe(
                [
                    (M.topic(serial, "order", tw.manufacturer), self.qos),
                    (M.topic(serial, "instantActions", tw.manufacturer), self.qos),
                ]
            )
            self._tasks.append(asyncio.create_task(self._listen(k)))
            await self.publish(tw.connect_messages(k))

    async def publish(self, outgoing: list[Outgoing]) -> None:
        for out in outgoing:
            k = self.twin.index[out.topic.split("/")[3]]
            qos = 1 if out.topic.endswith("/connection") else self.qos
            await self.clients[k].publish(out.topic, M.encode(out.message), qos, out.retain)
            self.sent += 1
            if out.topic.endswith("/state"):
                self._state_sent.setdefault(self.twin.serials[k], time.perf_counter())

    async def _listen(self, k: int) -> None:
        client = self.clients[k]
        while True:
            try:
                msg = await client.deliver_message()
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # a dropped connection: the vehicle runs on its fallback
                log.warning("vda5050: %s lost the broker (%s)", self.twin.serials[k], exc)
                await self.publish_local(self.twin.disconnected(k))
                return
            if msg is None:
                continue
            self.received += 1
            started = self._state_sent.pop(self.twin.serials[k], None)
            if started is not None and msg.topic.endswith("/order"):
                self.latencies.append(time.perf_counter() - started)
            await self.publish(self.twin.handle(msg.topic, bytes(msg.data)))
            self._progress.set()

    async def publish_local(self, outgoing: list[Outgoing]) -> None:
        """Publish from the vehicles that are still online (after one dropped)."""
        await self.publish(
            [o for o in outgoing if self.twin.online[self.twin.index[o.topic.split("/")[3]]]]
        )

    async def episode(self, seed: int) -> None:
        """Play one episode: reset the twin, then drive rounds as the orders come."""
        self._state_sent.clear()  # (states sent before, e.g. asked for by stateRequest)
        await self.publish(self.twin.reset(seed))
        while not self.twin.done:
            self._progress.clear()
            try:
                await asyncio.wait_for(self._progress.wait(), self.round_timeout)
            except TimeoutError:
                log.warning(
                    "vda5050: no message for %.0f s; vehicles follow their fallback",
                    self.round_timeout,
                )
                await self.publish(self.twin.expire())

    async def close(self) -> None:
        """Leave in an orderly way: ``connection`` OFFLINE, then disconnect."""
        for task in self._tasks:
            task.cancel()
        for k, client in enumerate(self.clients):
            with contextlib.suppress(Exception):
                out = self.twin.goodbye(k)
                await client.publish(out.topic, M.encode(out.message), 1, True)
                await client.disconnect()
        self.clients, self._tasks = [], []
