"""Running a test's coroutine with an overall deadline."""

from __future__ import annotations

import asyncio
from collections.abc import Coroutine
from typing import Any


def run(coro: Coroutine[Any, Any, Any], timeout: float = 15.0) -> Any:
    """Run ``coro`` to completion within ``timeout`` s, so a hang fails instead of stalling CI."""
    return asyncio.run(asyncio.wait_for(coro, timeout))
