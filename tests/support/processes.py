"""Starting ``curiosity`` (and other Python children) as subprocesses of the tests."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
import threading
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
"""The repository root: children run there and import the project from it."""
SHARED = Path(os.environ.get("CURIOSITY_SHARED", REPO.parent / "shared"))
"""The read-only ``shared/`` tree beside the checkout (PX4, real photographs); tests that need
it skip, naming this path, where it is absent. ``CURIOSITY_SHARED`` points elsewhere."""


def curiosity_command(*args: str) -> list[str]:
    """The command line of ``curiosity ARGS...``, run by this interpreter from the repository."""
    return [sys.executable, "-m", "curiosity_cli", *args]


def child_env() -> dict[str, str]:
    """This process's environment, with the repository first on the child's ``PYTHONPATH``."""
    path = os.environ.get("PYTHONPATH")
    return {**os.environ, "PYTHONPATH": str(REPO) if not path else f"{REPO}{os.pathsep}{path}"}


def sitl_world(log_path: Path) -> dict:
    """The world a ``curiosity sitl`` photographed (its scene's metadata: kinds, props, look),
    from the info it logged when it started running (in ``log_path``, its stderr)."""
    for line in log_path.read_text().splitlines():
        if " running: {" in line:
            return ast.literal_eval(line.split(" running: ", 1)[1])["world"]
    raise AssertionError(f"{log_path}: the simulator never logged that it was running")


class Runner:
    """``curiosity fly ...`` in a child process, its log lines drained (the child never
    blocks on a full pipe) and watched for patterns."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            curiosity_command(*args), stderr=subprocess.PIPE, text=True, cwd=REPO, env=child_env()
        )
        self.lines: list[str] = []
        self.changed = threading.Condition()
        threading.Thread(target=self._drain, daemon=True).start()

    def _drain(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            with self.changed:
                self.lines.append(line)
                self.changed.notify_all()

    def wait_for(self, *words: str, timeout_s: float = 120.0) -> None:
        """Until a log line holds all ``words`` (a bound, not a timing)."""
        with self.changed:
            found = self.changed.wait_for(
                lambda: any(all(w in line for w in words) for line in self.lines), timeout_s
            )
        assert found, f"no log line with {words}; last lines: {self.lines[-5:]}"

    def stop(self) -> None:
        """Kill the child if it is still running (from a test's ``finally``)."""
        if self.proc.poll() is None:
            self.proc.kill()
