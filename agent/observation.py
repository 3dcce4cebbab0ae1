"""The agent's observation, built in one place for the environment and the flight mission, so
the policy sees the same inputs in simulation and in flight.

The observation is the 84x84x5 state image (RGB, the tracked box, the detections), the position
(azimuth / 360), the share of the budget spent (``time / T``), the label coverage (ring
distance to the nearest view trained with a box, as a share of half the orbit; 1 before any),
the detector's best confidence at the view (0 with no detection drawn) and the track's age
(``Tracker.age``: 1 with no track) and the ring distance to the nearest view asked (as the
coverage, over every answered ask). The paper's network reads the first two; the time-,
coverage-, trainee- and asked-aware ones (:mod:`agent.dqn`) the others too.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from orbit.geometry import OrbitConfig
from orbit.space import AGENT_SIZE
from trainee.detector import Detections

Observation = dict[str, np.ndarray]
"""What every policy acts on (:class:`agent.policies.Policy`)."""


def draw_state(
    view: np.ndarray, tracked: np.ndarray | None, detections: Detections, scale: float
) -> np.ndarray:
    """The 84x84x5 state: RGB, the filled tracked box at 255, detections at 255 c.

    Detections are drawn lowest confidence first, so where boxes overlap the more confident one
    shows, as the paper specifies. ``scale`` maps trainee pixels to agent pixels.
    """
    state = np.zeros((AGENT_SIZE, AGENT_SIZE, 5), dtype=np.uint8)
    state[..., :3] = view

    def fill(channel: int, box: np.ndarray, value: int) -> None:
        x0, y0 = (max(0, math.floor(c * scale)) for c in box[:2])
        x1, y1 = (min(AGENT_SIZE, math.ceil(c * scale)) for c in box[2:])
        state[y0:y1, x0:x1, channel] = value

    if tracked is not None:
        fill(3, tracked, 255)
    for k in np.argsort(detections.scores, kind="stable"):
        fill(4, detections.boxes[k], round(255 * detections.scores[k]))
    return state


def coverage(orbit: OrbitConfig, view: int, boxed: Iterable[int]) -> float:
    """Ring distance from ``view`` to the nearest view trained with a box, as a share of half
    the orbit (0 on such a view, 1 at the opposite side or before any box).

    A second label pays most far from the first (docs/agent.md), but the image cannot show
    where earlier labels went, and the LSTM would have to remember it over more steps than a
    replayed sequence holds: the same reason the time input exists.
    """
    half = orbit.n_views // 2
    return min((orbit.ring_distance(view, b) for b in boxed), default=half) / half


def observation(
    state: np.ndarray,
    orbit: OrbitConfig,
    view: int,
    time: int,
    budget: int,
    boxed: Iterable[int] = (),
    detections: Detections | None = None,
    track_age: float = 1.0,
    asked: Iterable[int] = (),
) -> Observation:
    """The agent's observation: the state image, the position (azimuth / 360), the budget
    share spent, the label coverage (:func:`coverage` of the views in ``boxed``), the best
    confidence among ``detections`` (those drawn in the state), the track's age and the
    ring distance to the nearest view in ``asked`` (any answer; :func:`coverage`'s measure). The
    environment and the flight mission both build it here, so the policy sees the same inputs
    in simulation and in flight."""
    scores = detections.scores if detections is not None else np.zeros(0)
    return {
        "image": state,
        "position": np.array([orbit.azimuth_deg(view) / 360.0], dtype=np.float32),
        "time": np.array([min(1.0, time / budget)], dtype=np.float32),
        "coverage": np.array([coverage(orbit, view, boxed)], dtype=np.float32),
        "confidence": np.array([scores.max() if len(scores) else 0.0], dtype=np.float32),
        "track_age": np.array([min(1.0, max(0.0, track_age))], dtype=np.float32),
        "asked": np.array([coverage(orbit, view, asked)], dtype=np.float32),
    }
