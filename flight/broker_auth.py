"""The embedded (amqtt) broker's check of a client's username and password.

amqtt loads its plugins by dotted path, so this lives in a module of its own that imports amqtt:
``flight.broker`` stays importable without it. The users are held in memory, given by
:class:`flight.broker.EmbeddedBroker`; a demo broker's password is random and lives only as long
as the broker, so nothing is hashed to disk.
"""

from __future__ import annotations

import hmac
from dataclasses import dataclass, field

from amqtt.plugins.base import BaseAuthPlugin
from amqtt.session import Session


class PasswordAuthPlugin(BaseAuthPlugin):
    """Admits a client only with a known username and its password (compared in constant time);
    anonymous clients are refused."""

    async def authenticate(self, *, session: Session) -> bool | None:
        users: dict[str, str] = self._get_config_option("users", {}) or {}
        expected = users.get(session.username or "")
        if expected is None:
            return False
        given = (session.password or "").encode()
        return hmac.compare_digest(given, expected.encode())

    @dataclass
    class Config:
        """The broker's users."""

        users: dict[str, str] = field(default_factory=dict)
        """Username -> password."""
