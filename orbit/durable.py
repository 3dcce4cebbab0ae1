"""Durable writes: a crash (or a kill) leaves the old file or the new one, never half of one.

Everything the project writes that a later run reads back goes through here: operator answers
(made once, by a person, and never regenerable), scene directories, checkpoints, replay files,
evaluation results and flight summaries. The pattern is the usual one: write a temporary file
beside the target, fsync it, rename it over the target, fsync the directory so that the rename
itself reaches the disk.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any


def fsync_dir(directory: Path) -> None:
    """Make a rename in ``directory`` durable (the entry, not just the file, must reach disk)."""
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def replacing(path: Path) -> Iterator[Path]:
    """A temporary path to write ``path``'s new content to (for writers that want a file name,
    such as ``torch.save`` or ``np.savez``); on a clean exit it is fsynced and renamed over
    ``path``, on an error it is removed and ``path`` is left as it was."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        yield tmp
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def write_atomic(path: Path, data: bytes) -> None:
    """Replace ``path`` with ``data`` durably."""
    with replacing(path) as tmp, tmp.open("wb") as f:
        f.write(data)


def write_json_atomic(path: Path, doc: Any, **dumps: Any) -> None:
    """Replace ``path`` with ``json.dumps(doc, **dumps)`` durably."""
    write_atomic(path, json.dumps(doc, **dumps).encode())


def append_line(path: Path, line: str) -> None:
    """Append one line to ``path`` and fsync it: the commit point of an append-only log (a
    new file's directory entry is made durable too)."""
    new_file = not path.exists()
    with path.open("a", encoding="utf-8") as f:
        f.write(line.rstrip("\n") + "\n")
        f.flush()
        os.fsync(f.fileno())
    if new_file:
        fsync_dir(path.parent)


__all__ = ["append_line", "fsync_dir", "replacing", "write_atomic", "write_json_atomic"]
