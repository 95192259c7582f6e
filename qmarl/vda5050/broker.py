"""An MQTT broker started in-process (``amqtt``), for ``qmarl evaluate --vda5050`` without a
broker of one's own. It listens on the loopback interface only and allows anonymous clients;
a real deployment uses its own broker (``--vda5050 mqtt://HOST:PORT``, e.g. mosquitto)."""

from __future__ import annotations

import socket

__all__ = ["EmbeddedBroker", "free_port"]


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nobody listens on right now."""
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


class EmbeddedBroker:
    """``async with EmbeddedBroker() as url:`` an amqtt broker on ``127.0.0.1:<port>``."""

    def __init__(self, host: str = "127.0.0.1", port: int | None = None):
        self.host, self.port = host, port or free_port(host)
        self.broker = None

    @property
    def url(self) -> str:
        return f"mqtt://{self.host}:{self.port}"

    async def __aenter__(self) -> str:
        from amqtt.broker import Broker

        self.broker = Broker(
            {
                "listeners": {"default": {"type": "tcp", "bind": f"{self.host}:{self.port}"}},
                "plugins": {
                    "amqtt.plugins.authentication.AnonymousAuthPlugin": {"allow_anonymous": True}
                },
            }
        )
        await self.broker.start()
        return self.url

    async def __aexit__(self, *exc) -> None:
        if self.broker is not None:
            await self.broker.shutdown()
            self.broker = None
