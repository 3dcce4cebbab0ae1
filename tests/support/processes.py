"""Starting ``curiosity`` (and other Python children) as subprocesses of the tests."""

from __future__ import annotations

import os
import sys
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
