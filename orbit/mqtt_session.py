"""An MQTT subscription that survives broker outages, for every party of the operator
protocol: the drone's channel, the operator console and the simulated operator.

A broker restart or a dropped Wi-Fi link must not end the operator channel for the rest of a
flight. :class:`Session` connects and subscribes, hands each message to a callback that must
not raise, and after a lost connection reconnects with exponential backoff, subscribes again
and calls ``on_connect`` (where the drone re-publishes the requests still waiting).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
from collections.abc import Awaitable, Callable, Sequence

import aiomqtt

log = logging.getLogger(__name__)

NODELAY = ((socket.IPPROTO_TCP, socket.TCP_NODELAY, 1),)
"""Socket options for every MQTT client: a reply is one small packet, never worth delaying."""


class Session:
    """A client kept subscribed to ``topics`` ((topic, qos) pairs) until :meth:`close`."""

    def __init__(
        self,
        name: str,
        make_client: Callable[[], aiomqtt.Client],
        topics: Sequence[tuple[str, int]],
        on_message: Callable[[str, bytes], None],
        *,
        on_connect: Callable[[aiomqtt.Client], Awaitable[None]] | None = None,
        on_disconnect: Callable[[], None] | None = None,
        timeout_s: float = 5.0,
        first_delay_s: float = 0.25,
        max_delay_s: float = 5.0,
    ) -> None:
        self.name = name
        self.client: aiomqtt.Client | None = None
        """The connected client; None while the broker is unreachable."""
        self.outages = 0
        """Connections lost so far."""
        self._make_client = make_client
        self._topics = list(topics)
        self._on_message = on_message
        self._on_connect = on_connect
        self._on_disconnect = on_disconnect
        self._timeout_s = timeout_s
        self._delays = (first_delay_s, max_delay_s)

    async def connect(self) -> aiomqtt.Client:
        """Connect and subscribe (SUBACK received, so nothing sent after is missed); raises
        ``aiomqtt.MqttError`` if the broker cannot be reached."""
        client = self._make_client()
        await client.__aenter__()
        try:
            for topic, qos in self._topics:
                await client.subscribe(topic, qos=qos, timeout=self._timeout_s)
        except BaseException:
            with contextlib.suppress(aiomqtt.MqttError):
                await client.__aexit__(None, None, None)
            raise
        self.client = client
        if self._on_connect is not None:
            await self._on_connect(client)
        return client

    async def run(self) -> None:
        """Deliver messages until cancelled, reconnecting after every outage."""
        delay = self._delays[0]
        while True:
            try:
                client = self.client or await self.connect()
                delay = self._delays[0]
                async for message in client.messages:
                    payload = message.payload
                    if not isinstance(payload, bytes | bytearray):
                        payload = str(payload).encode()
                    self._on_message(str(message.topic), bytes(payload))
                raise aiomqtt.MqttError("the message stream ended")
            except aiomqtt.MqttError as exc:
                if self.client is not None:
                    self.outages += 1
                    log.warning("%s: broker connection lost (%s); reconnecting", self.name, exc)
                else:
                    log.info("%s: broker still unreachable (%s)", self.name, exc)
                await self._drop()
            await asyncio.sleep(delay)
            delay = min(2 * delay, self._delays[1])

    async def _drop(self) -> None:
        client, self.client = self.client, None
        if client is not None:
            if self._on_disconnect is not None:
                self._on_disconnect()
            with contextlib.suppress(aiomqtt.MqttError, TimeoutError):
                await asyncio.wait_for(client.__aexit__(None, None, None), self._timeout_s)

    async def close(self) -> None:
        """Disconnect (the caller has cancelled :meth:`run`)."""
        await self._drop()


__all__ = ["NODELAY", "Session"]
