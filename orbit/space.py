"""The exploration space: every view of one orbit, with the subject's box where it is visible.

This is the value the whole system trades in. The simulator renders one, a survey flight records
one, and the environment, the trainee's AP evaluation and the baselines all consume it, so a real
recorded orbit can stand in for a simulated one without any other change.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import cv2
import numpy as np

AGENT_SIZE = 84
"""Side of the square image in the agent's state (the paper's 84x84)."""


@dataclass(frozen=True, eq=False)
class ExplorationSpace:
    """All ``N`` views of one orbit, in view order (view ``i`` is at ``azimuths_deg[i]``)."""

    views: np.ndarray
    """(N, H, W, 3) uint8 RGB images at the trainee's resolution."""
    boxes: np.ndarray
    """(N, 4) float64 subject boxes, x0 y0 x1 y1 in pixels of ``views``; a NaN row: no subject."""
    azimuths_deg: np.ndarray
    """(N,) azimuth of each view in degrees."""
    visible_fraction: np.ndarray
    """(N,) fraction of the subject not hidden by obstacles; NaN where unknown (real imagery)."""
    metadata: dict[str, Any] = field(default_factory=dict)
    """JSON-serialisable facts about the scene (seed, subject, obstacles, orbit...)."""

    def __post_init__(self) -> None:
        views, boxes = self.views, self.boxes
        if views.ndim != 4 or views.shape[-1] != 3 or views.dtype != np.uint8:
            raise ValueError(f"views must be (N, H, W, 3) uint8, got {views.shape} {views.dtype}")
        n = views.shape[0]
        if n < 1:
            raise ValueError("an exploration space needs at least one view")
        if boxes.shape != (n, 4):
            raise ValueError(f"boxes must have shape ({n}, 4), got {boxes.shape}")
        for name in ("azimuths_deg", "visible_fraction"):
            if getattr(self, name).shape != (n,):
                raise ValueError(f"{name} must have shape ({n},), got {getattr(self, name).shape}")
        partial = np.isnan(boxes).any(axis=1) != np.isnan(boxes).all(axis=1)
        if partial.any():
            raise ValueError(f"boxes of views {np.flatnonzero(partial).tolist()} are partly NaN")
        for arr in (views, boxes, self.azimuths_deg, self.visible_fraction):
            arr.setflags(write=False)

    @property
    def n_views(self) -> int:
        return int(self.views.shape[0])

    @property
    def image_size(self) -> tuple[int, int]:
        """(height, width) of the trainee-resolution views."""
        return int(self.views.shape[1]), int(self.views.shape[2])

    @property
    def has_subject(self) -> np.ndarray:
        """(N,) bool: the view has a ground-truth box."""
        return ~np.isnan(self.boxes[:, 0])

    def box(self, view: int) -> np.ndarray | None:
        """The ground-truth box of a view, or None where the subject is hidden or absent."""
        b = self.boxes[view]
        return None if np.isnan(b[0]) else b.copy()

    @cached_property
    def agent_views(self) -> np.ndarray:
        """(N, 84, 84, 3) uint8 views for the agent's state, area-averaged from ``views``."""
        out = np.stack(
            [
                cv2.resize(v, (AGENT_SIZE, AGENT_SIZE), interpolation=cv2.INTER_AREA)
                for v in self.views
            ]
        )
        out.setflags(write=False)
        return out


def square_resized(
    space: ExplorationSpace, size: int = 128, min_kept: float = 0.5
) -> ExplorationSpace:
    """The space with every view centre-cropped to a square and area-resized to ``size``.

    The trainee and the agent work on square views at one resolution (the simulator's 128 px),
    but a real camera records 16:9 frames at its own resolution. Cropping the centre keeps the
    orbit geometry (the camera is aimed at the subject, so it sits at the centre) and the square
    FOV the orbit assumes; INTER_AREA averages pixels rather than aliasing them when shrinking.
    Boxes move with the crop and are clipped to it; one that keeps less than ``min_kept`` of its
    area inside the crop becomes "no subject", as an operator shown the cropped view would say.
    A space already ``size`` x ``size`` is returned unchanged.
    """
    if size < 1:
        raise ValueError(f"size must be >= 1, got {size}")
    h, w = space.image_size
    if h == w == size:
        return space
    side = min(h, w)
    x0, y0 = (w - side) // 2, (h - side) // 2
    views = np.stack(
        [
            cv2.resize(
                np.ascontiguousarray(v[y0 : y0 + side, x0 : x0 + side]),
                (size, size),
                interpolation=cv2.INTER_AREA,
            )
            for v in space.views
        ]
    )
    boxes = np.full_like(space.boxes, np.nan)
    for i, b in enumerate(space.boxes):
        if np.isnan(b[0]):
            continue
        moved = b - np.array([x0, y0, x0, y0], dtype=np.float64)
        clipped = np.clip(moved, 0.0, float(side))
        area = (b[2] - b[0]) * (b[3] - b[1])
        kept = (clipped[2] - clipped[0]) * (clipped[3] - clipped[1])
        if area > 0 and kept >= min_kept * area and min(clipped[2:] - clipped[:2]) > 0:
            boxes[i] = clipped * (size / side)
    metadata = {
        **space.metadata,
        "square_resized": {"from_hw": [h, w], "crop_xy_side": [x0, y0, side], "size": size},
    }
    return ExplorationSpace(
        views=views,
        boxes=boxes,
        azimuths_deg=space.azimuths_deg.copy(),
        visible_fraction=space.visible_fraction.copy(),
        metadata=metadata,
    )
