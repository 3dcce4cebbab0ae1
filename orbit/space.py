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
TRAINEE_SIZE = 128
"""Side of the trainee's square views. Cameras give larger native frames, which the operator
labels; :func:`trainee_view` is the one rule that turns them (and their boxes) into views."""


@dataclass(frozen=True, eq=False)
class ExplorationSpace:
    """All ``N`` views of one orbit, in view order (view ``i`` is at ``azimuths_deg[i]``)."""

    views: np.ndarray
    """(N, H, W, 3) uint8 RGB images: a rendered scene's at the trainee's resolution, a recorded
    orbit's (a survey, the SITL camera's space) the camera's native frames, of which
    :func:`square_resized` makes the trainee's views."""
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
        """(height, width) of the views."""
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


@dataclass(frozen=True)
class SquareCrop:
    """The one rule from a camera's native frame to the trainee's square view, and back.

    The trainee and the agent work on square views at one resolution (:data:`TRAINEE_SIZE`),
    but a camera records frames at its own resolution and aspect (the simulated camera renders
    256 px, a real one 16:9). The view is the centred square of side ``min(height, width)``,
    area-resized to ``size``: cropping the centre keeps the orbit geometry (the camera is aimed
    at the subject, so it sits at the centre) and the square FOV the orbit assumes; INTER_AREA
    averages pixels rather than aliasing them when shrinking. The operator labels the native
    frame; :meth:`box_to_view` carries that box onto the view, :meth:`box_to_frame` carries the
    trainee's boxes (detections, the track) back onto the frame to show them there.
    """

    height: int
    width: int
    size: int = TRAINEE_SIZE
    """Side of the view."""

    def __post_init__(self) -> None:
        if min(self.height, self.width, self.size) < 1:
            raise ValueError(f"sizes must be >= 1, got {self.height}x{self.width} -> {self.size}")

    @staticmethod
    def of(image: np.ndarray, size: int = TRAINEE_SIZE) -> SquareCrop:
        """The crop of an (H, W, ...) frame."""
        return SquareCrop(int(image.shape[0]), int(image.shape[1]), size)

    @property
    def side(self) -> int:
        """Side of the centred square cut from the frame, in frame pixels."""
        return min(self.height, self.width)

    @property
    def origin(self) -> tuple[int, int]:
        """(x0, y0): the square's top-left corner in frame pixels."""
        return (self.width - self.side) // 2, (self.height - self.side) // 2

    @property
    def scale(self) -> float:
        """View pixels per frame pixel."""
        return self.size / self.side

    @property
    def identity(self) -> bool:
        """The frame already is a view: nothing to crop or resize."""
        return self.height == self.width == self.size

    def view(self, image: np.ndarray) -> np.ndarray:
        """The trainee's (size, size, 3) view of ``image`` (``image`` itself if it is one)."""
        if tuple(image.shape[:2]) != (self.height, self.width):
            raise ValueError(f"image is {image.shape[:2]}, crop is for {self.height, self.width}")
        if self.identity:
            return image
        (x0, y0), side = self.origin, self.side
        square = np.ascontiguousarray(image[y0 : y0 + side, x0 : x0 + side])
        return cv2.resize(square, (self.size, self.size), interpolation=cv2.INTER_AREA)

    def box_to_view(self, box: np.ndarray | Any, min_kept: float = 0.5) -> np.ndarray | None:
        """An x0 y0 x1 y1 box in frame pixels, in view pixels: moved with the crop, clipped to
        it and scaled; None where less than ``min_kept`` of its area is inside the crop (as an
        operator shown the cropped view would say "not visible")."""
        b = np.asarray(box, dtype=np.float64).reshape(4)
        if np.isnan(b).any():
            return None
        x0, y0 = self.origin
        moved = b - np.array([x0, y0, x0, y0], dtype=np.float64)
        clipped = np.clip(moved, 0.0, float(self.side))
        area = (b[2] - b[0]) * (b[3] - b[1])
        kept = (clipped[2] - clipped[0]) * (clipped[3] - clipped[1])
        if area > 0 and kept >= min_kept * area and min(clipped[2:] - clipped[:2]) > 0:
            return clipped * self.scale
        return None

    def box_to_frame(self, boxes: np.ndarray | Any) -> np.ndarray:
        """Boxes in view pixels ((4,) or (K, 4)), in frame pixels (the inverse of the view's
        resize and crop; the crop is the whole view, so no clipping is needed)."""
        b = np.asarray(boxes, dtype=np.float64)
        x0, y0 = self.origin
        return b / self.scale + np.array([x0, y0, x0, y0], dtype=np.float64)


def trainee_view(
    image: np.ndarray,
    box: np.ndarray | Any | None = None,
    size: int = TRAINEE_SIZE,
    min_kept: float = 0.5,
) -> tuple[np.ndarray, np.ndarray | None]:
    """A native frame (and a box in its pixels) as the trainee sees them: the view and the box
    in view pixels (None for no box, or one that the crop cuts, see :meth:`SquareCrop.
    box_to_view`). The one rule, shared by the flight and every reader of recorded scenes."""
    crop = SquareCrop.of(image, size)
    return crop.view(image), None if box is None else crop.box_to_view(box, min_kept)


def square_resized(
    space: ExplorationSpace, size: int = TRAINEE_SIZE, min_kept: float = 0.5
) -> ExplorationSpace:
    """The space with every view made the trainee's (:class:`SquareCrop`, :func:`trainee_view`):
    centre-cropped to a square and area-resized to ``size``, boxes moved, clipped and scaled
    with it; one that keeps less than ``min_kept`` of its area inside the crop becomes "no
    subject". A space already ``size`` x ``size`` is returned unchanged.
    """
    if size < 1:
        raise ValueError(f"size must be >= 1, got {size}")
    h, w = space.image_size
    crop = SquareCrop(h, w, size)
    if crop.identity:
        return space
    views = np.stack([crop.view(v) for v in space.views])
    boxes = np.full_like(space.boxes, np.nan)
    for i, b in enumerate(space.boxes):
        mapped = crop.box_to_view(b, min_kept)
        if mapped is not None:
            boxes[i] = mapped
    x0, y0 = crop.origin
    metadata = {
        **space.metadata,
        "square_resized": {"from_hw": [h, w], "crop_xy_side": [x0, y0, crop.side], "size": size},
    }
    return ExplorationSpace(
        views=views,
        boxes=boxes,
        azimuths_deg=space.azimuths_deg.copy(),
        visible_fraction=space.visible_fraction.copy(),
        metadata=metadata,
    )
