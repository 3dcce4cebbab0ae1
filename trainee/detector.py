"""The interface every online detector implements, so the environment and the flight runner
can swap the fast cached-feature detector for the paper's SSD300 without other changes.

Views are referred to either by an index into the views registered with :meth:`Detector.prepare`
(the agent-training path, where a detector may cache per-episode work) or by an image array
(the flight path, where each frame is new).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

View = int | np.ndarray
"""A prepared view's index, or an (H, W, 3) uint8 RGB image."""

DETECTION_THRESHOLD = 0.3
"""Confidence below which detections are dropped for the agent's state (the paper's SSD value)."""


@dataclass(frozen=True)
class Detections:
    """Detections on one image, sorted by descending score."""

    boxes: np.ndarray
    """(K, 4) float64 x0 y0 x1 y1 pixels."""
    scores: np.ndarray
    """(K,) float64 confidences in [0, 1]."""

    @staticmethod
    def empty() -> Detections:
        return Detections(np.zeros((0, 4)), np.zeros(0))

    def above(self, threshold: float) -> Detections:
        keep = self.scores >= threshold
        return Detections(self.boxes[keep], self.scores[keep])

    def __len__(self) -> int:
        return int(self.scores.shape[0])


@runtime_checkable
class Detector(Protocol):
    """An online single-class detector (the paper's trainee model)."""

    def reset(self, seed: int | None = None) -> None:
        """Restore the base weights (the episode's P_0 model) and forget earlier events.

        ``seed`` seeds the detector's own randomness (augmentation, replay sampling), so an
        episode's training is repeatable.
        """
        ...

    def prepare(self, views: np.ndarray) -> None:
        """Register an episode's views, (N, H, W, 3) uint8, so they can be named by index."""
        ...

    def training_round(self, view: View, box: np.ndarray | None) -> float:
        """Gradient updates on ``view`` and augmented copies labelled with ``box``.

        ``box`` None means "no subject in this view": the round trains on negatives. Returns
        the mean training loss of the round.
        """
        ...

    def detect(
        self, views: Sequence[View] | np.ndarray, threshold: float = 0.0
    ) -> list[Detections]:
        """Detections with score >= ``threshold`` for each view."""
        ...
