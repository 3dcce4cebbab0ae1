"""Small pieces of the mission runner's plumbing: phase timings and Ctrl-C handling."""

from __future__ import annotations

import asyncio
import contextlib
import signal
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np


class Timings:
    """Wall seconds per phase, per occurrence."""

    def __init__(self) -> None:
        self.samples: dict[str, list[float]] = defaultdict(list)

    @contextlib.contextmanager
    def phase(self, name: str) -> Any:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.samples[name].append(time.perf_counter() - t0)

    def summary(self) -> dict[str, dict[str, float]]:
        return {
            k: {
                "count": len(v),
                "total_s": float(np.sum(v)),
                "mean_s": float(np.mean(v)),
                "max_s": float(np.max(v)),
            }
            for k, v in self.samples.items()
            if v
        }


@contextlib.contextmanager
def ctrl_c(on_interrupt: Callable[[], None]) -> Iterator[None]:
    """Within it, SIGINT calls ``on_interrupt`` and cancels the current task at once.

    The callback lets a runner also stop at its next step should a library swallow the
    cancellation (Python 3.11's ``wait_for`` can). Outside the main thread signals cannot be
    caught here; the caller's own handling applies.
    """
    loop, task = asyncio.get_running_loop(), asyncio.current_task()
    assert task is not None

    def interrupt() -> None:
        on_interrupt()
        task.cancel()

    try:
        loop.add_signal_handler(signal.SIGINT, interrupt)
    except (ValueError, RuntimeError):  # not the main thread
        yield
        return
    try:
        yield
    finally:
        loop.remove_signal_handler(signal.SIGINT)
