"""Strategies for the curiosity environment, all behind one protocol.

The evaluation harness and the flight mission know only :class:`Policy`: the learned agent and
every baseline act on the same observation (:mod:`agent.observation`), which the environment
and the mission build alike. Nothing here imports the environment or the simulator, so a
flight loads none of them; the oracle, which needs the environment, lives in
:mod:`agent.oracle`. The paper's baselines (Section 5.3):

- ``random``: a uniformly random action;
- ``orbit``: ask, then keep moving right, training on the tracked box, and ask again whenever
  the track fails;
- ``jumpN``: ask, then move right N times (training while tracked), then ask again;
- ``histT``: move right each step, and ask when the colour histogram of the view correlates
  below T with that of the last annotated view.

Two stronger references the paper did not have:

- ``uncertainty``: active learning's uncertainty (margin) sampling; move and train while
  tracked, and when the track is lost, ask only if the detector is unsure of the current view;
- ``disagreeT``: in the spirit of Semantic Curiosity (Chaplot et al., ECCV 2020) and
  Look-Around-and-Learn: move and train while tracked, and when the track is lost, ask where
  the detector's best box disagrees with its best box on the view before (IoU below ``1 - T``:
  the subject barely moves in 12 degrees, so a best box that jumps is a detector in doubt);
- ``oracle``: privileged look-ahead that tries asking and moving on a copy of the trainee and
  takes the best reward over a short horizon: a reference ceiling, not a deployable strategy;
- ``askAstayKgapG``: a hand-written rule (ask at most A times, train K rounds on each answer,
  then sweep on the track), which also guides the agent's exploration in training.
"""

from __future__ import annotations

import functools
import re
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import cv2
import numpy as np

from agent.idle import LapGuard
from agent.observation import Observation
from agent.steps import LEFT, REQUEST, RIGHT, STAY
from trainee.boxes import iou


@runtime_checkable
class Policy(Protocol):
    """A strategy: reset at each episode, then one action per step."""

    name: str

    def reset(self, seed: int | None = None) -> None: ...

    def act(self, observation: Observation) -> int: ...


def tracked(observation: Observation) -> bool:
    """Whether the state shows a tracked (or just annotated) box: channel 3."""
    return bool(observation["image"][..., 3].any())


class RandomPolicy:
    name = "random"

    def reset(self, seed: int | None = None) -> None:
        self._rng = np.random.default_rng(seed)

    def act(self, observation: Observation) -> int:
        return int(self._rng.integers(4))


class OrbitPolicy:
    """Keep moving right; ask whenever nothing is tracked. After an answer of "not visible"
    it moves on, so across an obstruction it asks once per view, as the paper describes."""

    name = "orbit"

    def reset(self, seed: int | None = None) -> None:
        self._asked = False

    def act(self, observation: Observation) -> int:
        if tracked(observation) or self._asked:
            self._asked = False
            return RIGHT
        self._asked = True
        return REQUEST


class JumpPolicy:
    """Ask, then move right ``n`` times (training while the track holds), then ask again."""

    def __init__(self, n: int) -> None:
        if n < 1:
            raise ValueError(f"jump n must be >= 1, got {n}")
        self.n = n
        self.name = f"jump{n}"

    def reset(self, seed: int | None = None) -> None:
        self._moves = None  # None: nothing asked yet

    def act(self, observation: Observation) -> int:
        if self._moves is None or self._moves >= self.n:
            self._moves = 0
            return REQUEST
        self._moves += 1
        return RIGHT


class AskStayPolicy:
    """Ask, train ``stays`` rounds on the answer, then move right training on the track; once
    the track is lost and ``gap`` moves have passed since the last ask, ask again, at most
    ``asks`` times in all.

    The paper's reward pays for AP and charges for asks, and on our scenes a few asks, each
    trained on many times, earn far more of it than any sweeping baseline. Epsilon-greedy
    exploration almost never strings together an ask and twenty stays, so episodes of these
    rules are mixed into training (``TrainConfig.guides``) to show the learner such sequences.
    """

    def __init__(self, asks: int, stays: int, gap: int) -> None:
        if asks < 1 or stays < 0 or gap < 0:
            raise ValueError(f"need asks >= 1, stays >= 0, gap >= 0; got {asks}, {stays}, {gap}")
        self.asks, self.stays, self.gap = asks, stays, gap
        self.name = f"ask{asks}stay{stays}gap{gap}"

    def reset(self, seed: int | None = None) -> None:
        self._asked = 0
        self._stayed = 0
        self._moves: int | None = None  # moves since the last ask; None: not asked yet

    def act(self, observation: Observation) -> int:
        is_tracked = tracked(observation)
        may_ask = self._moves is None or self._moves >= self.gap
        if not is_tracked and self._asked < self.asks and may_ask:
            self._asked += 1
            self._stayed, self._moves = 0, 0
            return REQUEST
        if is_tracked and self._stayed < self.stays:
            self._stayed += 1
            return STAY
        if self._moves is not None:
            self._moves += 1
        return RIGHT


HIST_CROP = 0.5
"""Side of the central region whose histogram is compared, as a fraction of the view."""


def colour_histogram(image: np.ndarray) -> np.ndarray:
    """Normalised hue-saturation histogram (30 x 32 bins) of the view's central region.

    The camera is aimed at the subject, so the centre is where the subject and what hides it
    are; over the whole view our flat-coloured ground dominates every histogram and views
    12-84 degrees apart still correlate above 0.9.
    """
    rgb = np.ascontiguousarray(image[..., :3])
    n = rgb.shape[0]
    a = round(n * (1 - HIST_CROP) / 2)
    hsv = cv2.cvtColor(np.ascontiguousarray(rgb[a : n - a, a : n - a]), cv2.COLOR_RGB2HSV)
    hist = cv2.calcHist([hsv], [0, 1], None, [30, 32], [0, 180, 0, 256])
    return cv2.normalize(hist, hist).flatten()


class HistogramPolicy:
    """Move right each step; ask when the view's histogram correlation with the last
    annotated view drops below ``threshold``."""

    def __init__(self, threshold: float) -> None:
        if not -1.0 <= threshold <= 1.0:
            raise ValueError(f"histogram threshold must be in [-1, 1], got {threshold}")
        self.threshold = threshold
        self.name = f"hist{threshold:g}"

    def reset(self, seed: int | None = None) -> None:
        self._reference: np.ndarray | None = None

    def act(self, observation: Observation) -> int:
        hist = colour_histogram(observation["image"])
        if self._reference is None or (
            cv2.compareHist(self._reference, hist, cv2.HISTCMP_CORREL) < self.threshold
        ):
            self._reference = hist
            return REQUEST
        return RIGHT


def detection_margin(observation: Observation) -> float:
    """Gap between the two most confident detections drawn in the state (channel 4).

    Detections are drawn as filled boxes of value 255 c, so the distinct values of the channel
    are the visible confidences. A small gap means the detector cannot tell which object is
    the subject: margin sampling, the detection form of uncertainty sampling. (The best
    confidence alone does not work here: the base model is a confident objectness detector
    that scores obstacles as highly as the subject.)
    """
    values = np.unique(observation["image"][..., 4])[::-1] / 255.0
    values = values[values > 0]
    if len(values) == 0:
        return 0.0
    return float(values[0] - (values[1] if len(values) > 1 else 0.0))


class UncertaintyPolicy:
    """Uncertainty sampling: while tracked, move and train; once the track is lost, ask
    where the detector is unsure (detection margin below ``margin``), else move on."""

    name = "uncertainty"

    def __init__(self, margin: float = 0.3) -> None:
        self.margin = margin

    def reset(self, seed: int | None = None) -> None:
        self._asked_here = False

    def act(self, observation: Observation) -> int:
        if tracked(observation):
            self._asked_here = False
            return RIGHT
        if detection_margin(observation) < self.margin and not self._asked_here:
            self._asked_here = True
            return REQUEST
        self._asked_here = False
        return RIGHT


class DisagreementPolicy:
    """Move and train while tracked; once the track is lost, ask where the detector's best box
    disagrees with its best box on the previous view by more than ``threshold`` (1 - IoU; 1
    where either view has no detection), at most once per view, else move on."""

    def __init__(self, threshold: float) -> None:
        if not 0.0 <= threshold <= 1.0:
            raise ValueError(f"disagreement threshold must be in [0, 1], got {threshold}")
        self.threshold = threshold
        self.name = f"disagree{threshold:g}"

    def reset(self, seed: int | None = None) -> None:
        self._previous: np.ndarray | None = None
        self._asked_here = False

    def act(self, observation: Observation) -> int:
        best = best_detection(observation)
        previous, self._previous = self._previous, best
        if tracked(observation) or self._asked_here:
            self._asked_here = False
            return RIGHT
        if previous is None or best is None or 1.0 - iou(previous, best) > self.threshold:
            self._asked_here = True
            return REQUEST
        return RIGHT


def best_detection(observation: Observation) -> np.ndarray | None:
    """The most confident detection drawn in the state (channel 4), as (x0, y0, x1, y1) agent
    pixels, or None. Boxes are drawn lowest confidence first, so the best one shows whole: its
    value's pixels span it."""
    channel = observation["image"][..., 4]
    top = channel.max()
    if top == 0:
        return None
    ys, xs = np.nonzero(channel == top)
    return np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], dtype=np.float64)


BASELINES = (
    "random",
    "orbit",
    "jump7",
    "jump10",
    "hist0.2",
    "hist0.7",
    "uncertainty",
    "disagree0.5",
    "oracle",
)


DEFAULT_AGENT = Path(__file__).parent / "weights" / "agent.pt"
"""The trained curiosity agent shipped with the package (``curiosity train`` makes one)."""


@functools.lru_cache(maxsize=4)
def _agent_network(path: str) -> Any:
    """The agent's Q-network, loaded once per file however many episodes use it."""
    from agent.agent_policy import AgentPolicy

    return AgentPolicy.from_checkpoint(path).network


def make_policy(name: str, checkpoint: str | None = None, guard: LapGuard | None = None) -> Policy:
    """A policy by strategy name: random, orbit, jumpN, histT, askAstayKgapG, uncertainty,
    disagreeT, or agent (the learned agent, from ``checkpoint`` or the shipped weights, with
    the lap ``guard``, None: the default). The oracle looks ahead in the environment, which
    builds it (:func:`agent.evaluate.build_policy`)."""
    if name == "agent":
        from agent.agent_policy import AgentPolicy

        path = Path(checkpoint) if checkpoint else DEFAULT_AGENT
        if not path.is_file():
            hint = "" if checkpoint else " (no trained agent ships yet: pass --checkpoint)"
            raise ValueError(f"agent checkpoint {path} not found{hint}")
        return AgentPolicy(_agent_network(str(path.resolve())), guard=guard)
    if name == "random":
        return RandomPolicy()
    if name == "orbit":
        return OrbitPolicy()
    if name == "uncertainty":
        return UncertaintyPolicy()
    if name == "oracle":
        raise ValueError("the oracle looks ahead in the simulator: only evaluation builds it")
    if m := re.fullmatch(r"jump(\d+)", name):
        return JumpPolicy(int(m.group(1)))
    if m := re.fullmatch(r"ask(\d+)stay(\d+)gap(\d+)", name):
        return AskStayPolicy(*(int(v) for v in m.groups()))
    if m := re.fullmatch(r"hist(-?\d*\.?\d+)", name):
        return HistogramPolicy(float(m.group(1)))
    if m := re.fullmatch(r"disagree(\d*\.?\d+)", name):
        return DisagreementPolicy(float(m.group(1)))
    raise ValueError(
        f"unknown strategy {name!r}: use random, orbit, jumpN, histT, askAstayKgapG, "
        "uncertainty, disagreeT, oracle or agent"
    )


__all__ = ["BASELINES", "LEFT", "REQUEST", "RIGHT", "STAY", "Policy", "make_policy"]
