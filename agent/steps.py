"""Algorithm 1's step rules, written once for the simulated environment and the flight alike.

Each step the policy chooses one of four actions on the orbit:

0. stay: if a box is tracked, a training round on the current view with it;
1. request ground truth: the operator's box (or "not visible") trains a round and starts the
   tracker (or stops it);
2. move left (alpha += delta alpha) and 3. move right (alpha -= delta alpha): if a box was
   tracked before the move, the view being left is trained on during the transit.

After every action the tracker is updated on the (new) current view; when it fails the tracked
box is gone. With ``TrackerConfig.count_stays`` off, only an update at a new view uses up the
track: a stay trains on the box without spending the lap it may still be carried. Before the
policy sees the state, the track is vetted against the detector's detections on that view
(:meth:`StepRules.vet`): a tracked box well inside a much larger confident detection is a part
of the subject and ends the track. A stay with nothing tracked trains nothing and costs no
time: it does not count towards the time budget.

:class:`StepRules` holds the trainee (detector and tracker) and where the episode stands. A
driver calls :meth:`StepRules.plan` with the action, does what the plan says with its own means
(:class:`agent.env.OrbitEnv` takes the answer from the simulator's truth and moves instantly;
:class:`flight.mission.Mission` asks over MQTT and flies the move while the training round runs
in a worker thread), reporting each training round with :meth:`StepRules.train` or
:meth:`StepRules.answer`, and ends the step with :meth:`StepRules.finish`. So the rules cannot
drift apart between simulation and flight, and a policy trained in one acts the same in the
other.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from orbit.geometry import OrbitConfig
from trainee.detector import Detections, Detector, View
from trainee.tracker import Tracker

STAY, REQUEST, LEFT, RIGHT = 0, 1, 2, 3
ACTIONS = (STAY, REQUEST, LEFT, RIGHT)
ACTION_NAMES = ("stay", "request", "left", "right")


@dataclass(frozen=True)
class StepPlan:
    """What one action will do, decided before anything happens."""

    action: int
    view: int
    """The view the step starts at: where an ask or a training round belongs."""
    next_view: int
    """The view the step ends at: the neighbour for a move, else ``view``."""
    asks: bool
    """Ask the operator for ``view``'s box; the driver reports the answer to
    :meth:`StepRules.answer` (or nothing, if none came)."""
    box: np.ndarray | None
    """Without an ask: the tracked box a training round on ``view`` uses (None: no round)."""

    @property
    def moves(self) -> bool:
        return self.action in (LEFT, RIGHT)


@dataclass(frozen=True)
class StepInfo:
    """What a step did, as the drivers report it."""

    action: int
    view: int
    """The current view after the step."""
    requested: bool
    trained: bool
    """Whether a training round ran in this step (an answered ask, or a tracked box)."""
    tracked_box: np.ndarray | None
    """The tracker's box on the current view after the step (None: nothing tracked)."""
    timed: bool
    """Whether this step cost time (all but a stay that trained nothing)."""
    time: int
    """Steps so far that cost time."""
    steps: int
    """All steps so far."""


class StepRules:
    """The trainee's side of Algorithm 1 over one orbit (see the module docstring)."""

    def __init__(self, orbit: OrbitConfig, detector: Detector, tracker: Tracker) -> None:
        self.orbit = orbit
        self.detector = detector
        self.tracker = tracker
        self.reset(0)

    def reset(self, view: int) -> None:
        """Start an episode at ``view`` with nothing tracked (the detector and tracker are the
        driver's to reset: their seeds and prepared views are its business)."""
        self.view = int(view) % self.orbit.n_views
        self.tracked: np.ndarray | None = None
        self.boxed: set[int] = set()
        """Views trained on with a box (the operator's or the tracker's): the label coverage."""
        self.asked: set[int] = set()
        """Views whose ask was answered, a box or "not visible": the asked input."""
        self.time = 0
        self.steps = 0
        self._trained = False

    @property
    def trained(self) -> bool:
        """Whether a training round has run in the step under way (so detections are stale)."""
        return self._trained

    def plan(self, action: int) -> StepPlan:
        """The plan of ``action`` from the current view (ValueError for a non-action)."""
        if action not in ACTIONS:
            raise ValueError(f"action must be 0-3, got {action!r}")
        self._trained = False
        asks = action == REQUEST
        next_view = self.view
        if action in (LEFT, RIGHT):
            next_view = self.orbit.neighbour(self.view, 1 if action == LEFT else -1)
        return StepPlan(action, self.view, next_view, asks, None if asks else self.tracked)

    def train(self, sample: View, box: np.ndarray | None) -> float:
        """One training round on the plan's view (``sample``: its index among the prepared
        views, or its image) labelled with ``box``; returns the round's loss."""
        loss = self.detector.training_round(sample, box)
        self._trained = True
        if box is not None:
            self.boxed.add(self.view)
        return loss

    def answer(self, sample: View, image: np.ndarray, box: np.ndarray | None) -> None:
        """The operator's answer to the plan's ask: a training round with it, then the tracker
        starts on the box in ``image`` (or stops, for "not visible")."""
        self.train(sample, box)
        self.asked.add(self.view)
        if box is None:
            self.tracker.reset()
        else:
            self.tracker.init(image, box)
        self.tracked = None if box is None else np.asarray(box, dtype=np.float64)

    def finish(
        self, plan: StepPlan, image: np.ndarray, current: Detections | None = None
    ) -> StepInfo:
        """End the step at ``plan.next_view``, whose view is ``image``: the tracker follows the
        box into it (vetted against ``current``, the detector's detections there, where the
        driver has them already), and the clock advances unless the step was a stay that
        trained nothing."""
        self.view = plan.next_view
        box = self.tracker.update(image, moved=plan.moves)
        self.tracked = None if box is None else np.asarray(box, dtype=np.float64)
        if current is not None:
            self.vet(current)
        timed = plan.action != STAY or self._trained
        self.steps += 1
        self.time += timed
        return StepInfo(
            action=plan.action,
            view=self.view,
            requested=plan.asks,
            trained=self._trained,
            tracked_box=None if self.tracked is None else self.tracked.copy(),
            timed=timed,
            time=self.time,
            steps=self.steps,
        )

    def vet(self, current: Detections) -> None:
        """End the track if the detector's detections on the current view show its box to be a
        part of the subject (:meth:`trainee.tracker.Tracker.vet`). The flight calls this when
        it has detected on the new frame, the environment through :meth:`finish`."""
        if self.tracked is not None and self.tracker.vet(current.boxes, current.scores):
            self.tracked = None


__all__ = [
    "ACTIONS",
    "ACTION_NAMES",
    "LEFT",
    "REQUEST",
    "RIGHT",
    "STAY",
    "StepInfo",
    "StepPlan",
    "StepRules",
]
