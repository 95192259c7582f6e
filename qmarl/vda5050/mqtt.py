"""The master control on an MQTT broker: one ``amqtt`` client subscribed to its fleets'
``connection``, ``factsheet`` and ``state`` topics, publishing the orders
:class:`~qmarl.vda5050.master.MasterControl` answers."""

from __future__ import annotations

import asyncio
import contextlib
import logging

from qmarl.vda5050.master import MasterControl

__all__ = ["MqttMaster"]

log = logging.getLogger("qmarl.vda5050")


class MqttMaster:
    """``master`` as the MQTT client ``client_id`` of the broker at ``url``
    (``mqtt://[user:password@]host:port``; ``mqtts://`` with ``cafile`` for TLS)."""

    def __init__(
        self,
        master: MasterControl,
        url: str,
        qos: int = 0,
        cafile: str | None = None,
        client_id: str = "qmarl-master",
    ):
        self.master, self.url, self.qos, self.cafile = master, url, qos, cafile
        self.client_id = client_id
        self.client = None
        self._task: asyncio.Task | None = None
        self.received = 0
        self.sent = 0

    async def connect(self) -> None:
        from amqtt.client import MQTTClient

        self.client = MQTTClient(
            client_id=self.client_id,
            config={"auto_reconnect": False, "keep_alive": 60, "default_qos": self.qos},
        )
        await self.client.connect(self.url, cafile=self.cafile)
        await self.client.subscribe([(t, self.qos) for t in self.master.subscriptions()])
        self._task = asyncio.create_task(self._listen())

    async def _listen(self) -> None:
        encode = self.master.codec.encode
        while True:
            msg = await self.client.deliver_message()
            if msg is None:
                continue
            self.received += 1
            for topic, order in self.master.handle(msg.topic, bytes(msg.data)):
                await self.client.publish(topic, encode(order), self.qos, False)
                self.sent += 1

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
        if self.client is not None:
            with contextlib.suppress(Exception):
                await self.client.disconnect()
        self.client = self._task = None
