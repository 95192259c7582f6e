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
    (``mqtt://[user:password@]host:port``; ``mqtts://`` with ``cafile`` for TLS). A batching
    master control (``MasterControl(batch=True)``) decides ``batch_window`` seconds after the
    first complete round, every fleet complete by then in one call of the policy."""

    def __init__(
        self,
        master: MasterControl,
        url: str,
        qos: int = 0,
        cafile: str | None = None,
        client_id: str = "qmarl-master",
        batch_window: float = 0.005,
    ):
        self.master, self.url, self.qos, self.cafile = master, url, qos, cafile
        self.client_id, self.batch_window = client_id, batch_window
        self._flush: asyncio.Task | None = None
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
        while True:
            msg = await self.client.deliver_message()
            if msg is None:
                continue
            self.received += 1
            await self._publish(self.master.handle(msg.topic, bytes(msg.data)))
            if self.master.pending and self._flush is None:
                self._flush = asyncio.create_task(self._flush_after())

    async def _flush_after(self) -> None:
        """A batching master control's orders, ``batch_window`` seconds after the first
        complete round (the states arriving meanwhile join the batch)."""
        await asyncio.sleep(self.batch_window)
        self._flush = None
        await self._publish(self.master.flush())

    async def _publish(self, messages) -> None:
        for topic, message in messages:
            await self.client.publish(topic, self.master.codec.encode(message), self.qos, False)
            self.sent += 1

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
        if self.client is not None:
            with contextlib.suppress(Exception):
                await self.client.disconnect()
        self.client = self._task = None
