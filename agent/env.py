"""The curiosity environment: Algorithm 1 of the paper as a Gymnasium environment.

Each step the policy chooses one of four actions on the orbit:

0. stay: if a box is tracked, a training round on the current view with it;
1. request ground truth: the operator's box (or "not visible") trains a round and starts the
   tracker;
2. move left (alpha += delta alpha) and 3. move right (alpha -= delta alpha): if a box was
   tracked before the move, the previous view is trained on during the transit.

After every action the tracker is updated on the (new) current view; when it fails the tracked
box is gone. The reward after step i is ``w_p clip(10 (P_i - P_{i-1}), -1, 1) + (1 - w_p) R_gt``
with ``R_gt = -1`` on a request, where ``P_i`` is the trainee's AP over the whole exploration
space. A stay with nothing tracked costs no time: it does not count towards the budget ``T``, and
``max_steps`` caps the total so that no episode runs forever.

The observation is the 84x84x5 state, the position (azimuth / 360), the share of the budget
spent (``time / T``) and the label coverage (ring distance to the nearest view trained with a
box, as a share of half the orbit; 1 before any). The paper's network reads the first two; the
time-aware and coverage-aware ones (``agent.dqn``) the others too.

The exploration space comes from the simulator by scene seed, or from ``options["space"]`` (a
recorded real orbit). AP is only recomputed after a training round: nothing else changes it.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar

import cv2
import gymnasium as gym
import numpy as np
from gymnasium import spaces

from agent.orbit import OrbitConfig
from agent.space import AGENT_SIZE, ExplorationSpace
from sitl.scene import render_space
from sitl.world import SceneConfig
from trainee.detector import DETECTION_THRESHOLD, Detections, Detector
from trainee.factory import make_detector
from trainee.metrics import average_precision
from trainee.tracker import Tracker, TrackerConfig

STAY, REQUEST, LEFT, RIGHT = 0, 1, 2, 3
ACTION_NAMES = ("stay", "request", "left", "right")


@dataclass(frozen=True)
class EnvConfig:
    """One episode's rules; the defaults are the paper's."""

    scene: SceneConfig = field(default_factory=SceneConfig)
    """Scenes drawn for episodes (its ``n_obs`` range is what a curriculum moves)."""
    budget: int = 100
    """Time budget T: steps that cost time (all but a stay with nothing tracked)."""
    max_steps: int = 400
    """Hard cap on all steps, timed or not (truncation)."""
    w_p: float = 0.8
    """Weight of the learning reward against the asking penalty."""
    reward_scale: float = 10.0
    """Factor on the AP gain before clipping to [-1, 1]."""
    detector: str = "fast"
    """Trainee detector: "fast", "naive" or "ssd300"."""
    detection_threshold: float = DETECTION_THRESHOLD
    """Detections below this confidence are left out of the state (paper: 0.3)."""
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    """The trainee's tracker."""
    random_start: bool = True
    """Start at a random view (else view 0), unless ``options["start_view"]`` is given."""

    def __post_init__(self) -> None:
        if self.budget < 1:
            raise ValueError(f"budget must be >= 1, got {self.budget}")
        if self.max_steps < self.budget:
            raise ValueError(f"max_steps ({self.max_steps}) must be >= budget ({self.budget})")
        if not 0.0 <= self.w_p <= 1.0:
            raise ValueError(f"w_p must be in [0, 1], got {self.w_p}")
        if not self.reward_scale > 0.0:
            raise ValueError(f"reward_scale must be > 0, got {self.reward_scale}")

    @property
    def orbit(self) -> OrbitConfig:
        return self.scene.orbit


def reward(config: EnvConfig, ap_gain: float, requested: bool) -> float:
    """The paper's Eq. 3-5: weighted, clipped learning reward plus the asking penalty."""
    learning = min(max(config.reward_scale * ap_gain, -1.0), 1.0)
    return config.w_p * learning + (1.0 - config.w_p) * (-1.0 if requested else 0.0)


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

    A second label pays most far from the first (README: the agent), but the image cannot show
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
) -> dict[str, np.ndarray]:
    """The agent's observation: the state image, the position (azimuth / 360), the budget
    share spent and the label coverage (:func:`coverage` of the views in ``boxed``). The
    environment and the flight mission both build it here, so the policy sees the same inputs
    in simulation and in flight."""
    return {
        "image": state,
        "position": np.array([orbit.azimuth_deg(view) / 360.0], dtype=np.float32),
        "time": np.array([min(1.0, time / budget)], dtype=np.float32),
        "coverage": np.array([coverage(orbit, view, boxed)], dtype=np.float32),
    }


class OrbitEnv(gym.Env):
    """Algorithm 1 over one exploration space per episode (see the module docstring)."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"]}

    def __init__(
        self,
        config: EnvConfig | None = None,
        detector: Detector | None = None,
        render_mode: str | None = None,
    ) -> None:
        self.config = config or EnvConfig()
        self.detector = detector or make_detector(self.config.detector)
        self.tracker = Tracker(self.config.tracker)
        self.render_mode = render_mode
        n = self.config.orbit.n_views
        self.action_space = spaces.Discrete(4)
        self.observation_space = spaces.Dict(
            {
                "image": spaces.Box(0, 255, (AGENT_SIZE, AGENT_SIZE, 5), dtype=np.uint8),
                "position": spaces.Box(0.0, 1.0, (1,), dtype=np.float32),
                "time": spaces.Box(0.0, 1.0, (1,), dtype=np.float32),
                "coverage": spaces.Box(0.0, 1.0, (1,), dtype=np.float32),
            }
        )
        self._n = n
        self.space: ExplorationSpace | None = None

    # -- episode ---------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        options = options or {}
        if "space" in options:
            self.space = options["space"]
            self.scene_seed = options.get("scene_seed")
        else:
            self.scene_seed = int(options.get("scene_seed", self.np_random.integers(2**31 - 1)))
            self.space = render_space(self._scene_config(options), self.scene_seed)
        if self.space.n_views != self._n:
            raise ValueError(
                f"the exploration space has {self.space.n_views} views, the orbit {self._n}"
            )
        start = options.get("start_view")
        if start is None:
            start = int(self.np_random.integers(self._n)) if self.config.random_start else 0
        self.view = int(start) % self._n
        self.detector.reset(seed=int(self.np_random.integers(2**31 - 1)))
        self.detector.prepare(np.ascontiguousarray(self.space.views))
        self.tracker.reset()
        self.tracked: np.ndarray | None = None
        self.boxed: set[int] = set()
        """Views trained on with a box (the operator's or the tracker's), for the coverage."""
        self._scale = AGENT_SIZE / self.space.image_size[1]
        self._evaluate()
        self.P = [self.ap]
        self.u: list[int] = []
        self.actions: list[int] = []
        self.time = 0
        self.steps = 0
        return self._observation(), self._info(trained=False, requested=False)

    def _scene_config(self, options: dict[str, Any]) -> SceneConfig:
        """The configured scene with ``options["n_obs"]`` and ``options["decoys"]`` applied."""
        changes: dict[str, Any] = {}
        n_obs = options.get("n_obs")
        if n_obs is not None:
            lo, hi = (n_obs, n_obs) if isinstance(n_obs, int) else n_obs
            changes["n_obs"] = (int(lo), int(hi))
        if options.get("decoys") is not None:
            changes["decoys"] = int(options["decoys"])
        return replace(self.config.scene, **changes) if changes else self.config.scene

    def _evaluate(self) -> None:
        """AP over all views, keeping the detections (the current view's feed the state)."""
        assert self.space is not None
        self.detections = self.detector.detect(range(self._n))
        self.ap = average_precision(self.detections, self.space.boxes)

    # -- step --------------------------------------------------------------------------------
    def step(self, action: int) -> tuple[dict[str, np.ndarray], float, bool, bool, dict]:
        assert self.space is not None, "call reset() first"
        action = int(action)
        if not self.action_space.contains(action):
            raise ValueError(f"action must be 0-3, got {action!r}")
        trained = requested = False
        if action == REQUEST:
            requested = True
            truth = self.space.box(self.view)
            self.detector.training_round(self.view, truth)
            trained = True
            if truth is None:
                self.tracker.reset()
            else:
                self.tracker.init(self.space.views[self.view], truth)
                self.boxed.add(self.view)
        elif self.tracked is not None:  # stay or move: train on the tracked box first
            self.detector.training_round(self.view, self.tracked)
            trained = True
            self.boxed.add(self.view)
        if action in (LEFT, RIGHT):
            self.view = self.config.orbit.neighbour(self.view, 1 if action == LEFT else -1)
        self.tracked = self.tracker.update(self.space.views[self.view])

        previous = self.ap
        if trained:
            self._evaluate()
        timed = action != STAY or trained
        self.steps += 1
        self.actions.append(action)
        if timed:
            self.time += 1
            self.P.append(self.ap)
            self.u.append(int(requested))
        r = reward(self.config, self.ap - previous, requested)
        terminated = self.time >= self.config.budget
        truncated = not terminated and self.steps >= self.config.max_steps
        return self._observation(), r, terminated, truncated, self._info(trained, requested)

    # -- views of the state ------------------------------------------------------------------
    def _observation(self) -> dict[str, np.ndarray]:
        assert self.space is not None
        current = self.detections[self.view].above(self.config.detection_threshold)
        image = draw_state(self.space.agent_views[self.view], self.tracked, current, self._scale)
        return observation(
            image, self.config.orbit, self.view, self.time, self.config.budget, self.boxed
        )

    def _info(self, trained: bool, requested: bool) -> dict[str, Any]:
        return {
            "P": self.ap,
            "u": int(requested),
            "sum_u": int(sum(self.u)),
            "tracked_box": None if self.tracked is None else self.tracked.copy(),
            "trained": trained,
            "view": self.view,
            "time": self.time,
            "steps": self.steps,
            "scene_seed": self.scene_seed,
        }

    def render(self) -> np.ndarray | None:
        """The current state as an RGB picture: the view with tracked and detected boxes."""
        if self.render_mode != "rgb_array" or self.space is None:
            return None
        img = np.ascontiguousarray(self.space.views[self.view]).copy()
        for box, score in zip(
            self.detections[self.view].boxes, self.detections[self.view].scores, strict=True
        ):
            if score >= self.config.detection_threshold:
                p0, p1 = tuple(int(v) for v in box[:2]), tuple(int(v) for v in box[2:])
                cv2.rectangle(img, p0, p1, (255, int(255 * (1 - score)), 0), 1)
        if self.tracked is not None:
            p0, p1 = (
                tuple(int(v) for v in self.tracked[:2]),
                tuple(int(v) for v in self.tracked[2:]),
            )
            cv2.rectangle(img, p0, p1, (0, 255, 0), 1)
        return img
