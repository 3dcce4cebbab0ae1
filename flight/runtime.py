"""Small pieces of the mission runner's plumbing: phase timings, interrupt handling, and
children that die with the runner."""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import signal
import sys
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
                "median_s": float(np.median(v)),
                "p95_s": float(np.percentile(v, 95)),
                "max_s": float(np.max(v)),
            }
            for k, v in self.samples.items()
            if v
        }


INTERRUPTS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
"""Ctrl-C, a service or container stop, and a dropped terminal or SSH session: each must end a
flight the same safe way, never kill the runner with the vehicle in the air."""


@contextlib.contextmanager
def interrupts(on_signal: Callable[[int], None]) -> Iterator[None]:
    """Within it, each of :data:`INTERRUPTS` calls ``on_signal(signum)`` in the event loop
    instead of ending the process; the callback decides what to stop. Outside the main thread
    signals cannot be caught here; the caller's own handling applies."""
    loop = asyncio.get_running_loop()
    installed = []
    try:
        for signum in INTERRUPTS:
            try:
                loop.add_signal_handler(signum, on_signal, signum)
            except (ValueError, RuntimeError):  # not the main thread
                break
            installed.append(signum)
        yield
    finally:
        for signum in installed:
            loop.remove_signal_handler(signum)


PR_SET_PDEATHSIG = 1
"""prctl(2) option: the signal a process gets when the thread that started it dies."""


def die_with_parent() -> None:
    """``preexec_fn`` for the runner's children (the simulator, a mosquitto it starts): SIGTERM
    them when the runner dies, even by SIGKILL, which no handler of ours can see. They run in
    their own session so that a terminal's Ctrl-C reaches only the runner, which then still has
    a vehicle to land; this keeps them from outliving it. Linux only; elsewhere a no-op.

    The signal is tied to the starting *thread*: start children from a thread that lives as
    long as they should (the main thread, in the CLI and the tests)."""
    if not sys.platform.startswith("linux"):
        return
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


ABANDONED = "left to the vehicle's failsafe: the runner was forced to exit during the return"
"""``safe_state`` after a third signal: the autopilot's own link-loss failsafe brings it home."""


class MissionInterrupted(KeyboardInterrupt):
    """The mission ended on a signal (SIGINT, SIGTERM or SIGHUP) after making the vehicle safe,
    or, after a third signal, leaving it to its own failsafe; ``signum`` names the first."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def leaf(group: BaseExceptionGroup) -> BaseException:
    """The first non-cancellation exception in a (nested) exception group."""
    for exc in group.exceptions:
        if isinstance(exc, BaseExceptionGroup):
            return leaf(exc)
        if not isinstance(exc, asyncio.CancelledError):
            return exc
    return group.exceptions[0]
