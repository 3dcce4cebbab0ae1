"""Small synthetic inputs, and readers of what the runs under test write."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from orbit.space import ExplorationSpace


def solid_jpeg(value: int, height: int, width: int) -> bytes:
    """A JPEG frame of one grey level ``value`` (a fake camera frame)."""
    ok, buf = cv2.imencode(".jpg", np.full((height, width, 3), value, np.uint8))
    assert ok
    return buf.tobytes()


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    """The records of a JSON-lines file (blank lines skipped); none if it does not exist."""
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def space_with_subject_at(views: set[int]) -> ExplorationSpace:
    """A 30-view space of blank 16x16 views whose subject is boxed in ``views`` only."""
    boxes = np.full((30, 4), np.nan)
    for v in views:
        boxes[v] = [40, 40, 80, 80]
    return ExplorationSpace(
        views=np.zeros((30, 16, 16, 3), np.uint8),
        boxes=boxes,
        azimuths_deg=np.arange(30) * 12.0,
        visible_fraction=np.full(30, np.nan),
    )


def steps_per_entity(path: Path) -> dict[str, list[int]]:
    """The ``step`` values logged under each entity of a Rerun recording, sorted."""
    import rerun as rr

    steps: dict[str, list[int]] = defaultdict(list)
    for chunk in rr.chunk.RrdReader(path).stream().to_chunks():
        batch = chunk.to_record_batch()
        if "step" in batch.schema.names:
            steps[chunk.entity_path] += batch.column("step").to_pylist()
    return {k: sorted(v) for k, v in steps.items()}
