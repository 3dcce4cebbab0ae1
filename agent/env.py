"""The curiosity environment: Algorithm 1 of the paper as a Gymnasium environment.

The step rules (what stay, request and the moves do, and the tracker after each) are
:mod:`agent.steps`'s, shared with the flight mission; the observation is
:mod:`agent.observation`'s. This module adds what only simulation has: an exploration space
per episode (rendered by scene seed, or ``options["space"]``, a recorded real orbit), the
simulator's truth as the operator's answer, the trainee's AP over the whole space after each
training round, and the reward after step i, ``w_p clip(10 (P_i - P_{i-1}), -1, 1) +
(1 - w_p) R_gt`` with ``R_gt = -1`` on a request, less ``return_cost`` for a move back to the
view the previous move left when neither move trained. ``max_steps`` caps all steps, timed or
not, so that no episode runs forever (stays with nothing tracked cost no time).

Importing this module registers the environment as ``curiosity/Orbit-v0``
(``gymnasium.make("agent.env:curiosity/Orbit-v0")`` imports and makes it in one call).
"""

from __future__ import annotations

from dataclasses import asdict, replace
from typing import Any, ClassVar

import cv2
import gymnasium as gym
import numpy as np
from gymnasium import spaces

from agent.config import EnvConfig
from agent.idle import IdleConfig, IdleWatch
from agent.observation import Observation, draw_state, observation
from agent.steps import STAY, StepInfo, StepRules
from orbit.space import AGENT_SIZE, ExplorationSpace
from scenes.scene import render_space
from scenes.world import SceneConfig
from trainee.detector import Detector
from trainee.factory import make_detector
from trainee.metrics import average_precision
from trainee.tracker import Tracker

ENV_ID = "curiosity/Orbit-v0"


def reward(config: EnvConfig, ap_gain: float, requested: bool) -> float:
    """The paper's Eq. 3-5: weighted, clipped learning reward plus the asking penalty."""
    learning = min(max(config.reward_scale * ap_gain, -1.0), 1.0)
    return config.w_p * learning + (1.0 - config.w_p) * (-1.0 if requested else 0.0)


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
        self.rules = StepRules(self.config.orbit, self.detector, self.tracker)
        self.render_mode = render_mode
        n = self.config.orbit.n_views
        self.action_space = spaces.Discrete(4)
        self.observation_space = spaces.Dict(
            {
                "image": spaces.Box(0, 255, (AGENT_SIZE, AGENT_SIZE, 5), dtype=np.uint8),
                "position": spaces.Box(0.0, 1.0, (1,), dtype=np.float32),
                "time": spaces.Box(0.0, 1.0, (1,), dtype=np.float32),
                "coverage": spaces.Box(0.0, 1.0, (1,), dtype=np.float32),
                "confidence": spaces.Box(0.0, 1.0, (1,), dtype=np.float32),
                "track_age": spaces.Box(0.0, 1.0, (1,), dtype=np.float32),
                "asked": spaces.Box(0.0, 1.0, (1,), dtype=np.float32),
            }
        )
        self._n = n
        self.space: ExplorationSpace | None = None
        self.budget = self.config.budget
        """The time budget T of the current episode (``options["budget"]``, else the config's)."""
        self._max_steps = self.config.max_steps
        self._returns = IdleWatch(IdleConfig(moves=2))
        """``return_cost``'s rule: a move chosen with nothing tracked (it trains nothing) that
        reverses the one before, as ``agent.idle`` counts the back-and-forth."""

    # -- episode ---------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Observation, dict[str, Any]]:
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
        # A budget for this episode only (training on several budgets); the step cap follows.
        self.budget = int(options.get("budget", self.config.budget))
        if self.budget < 1:
            raise ValueError(f"budget must be >= 1, got {self.budget}")
        self._max_steps = self.config.max_steps * self.budget // self.config.budget
        start = options.get("start_view")
        if start is None:
            start = int(self.np_random.integers(self._n)) if self.config.random_start else 0
        self.rules.reset(int(start))
        self.detector.reset(seed=int(self.np_random.integers(2**31 - 1)))
        self.detector.prepare(np.ascontiguousarray(self.space.views))
        self.tracker.reset()
        self._scale = AGENT_SIZE / self.space.image_size[1]
        self._evaluate()
        self.P = [self.ap]
        self.u: list[int] = []
        self.actions: list[int] = []
        self._returns.reset()
        info = StepInfo(STAY, self.view, False, False, None, False, 0, 0)
        return self._observation(), self._info(info)

    # -- where the episode stands (the step rules hold it) ----------------------------------
    @property
    def view(self) -> int:
        return self.rules.view

    @property
    def tracked(self) -> np.ndarray | None:
        return self.rules.tracked

    @property
    def boxed(self) -> set[int]:
        """Views trained on with a box (the operator's or the tracker's), for the coverage."""
        return self.rules.boxed

    @property
    def time(self) -> int:
        return self.rules.time

    @property
    def steps(self) -> int:
        return self.rules.steps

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
    def step(self, action: int) -> tuple[Observation, float, bool, bool, dict[str, Any]]:
        assert self.space is not None, "call reset() first"
        plan = self.rules.plan(int(action))
        if plan.asks:  # the simulator's truth answers at once
            self.rules.answer(plan.view, self.space.views[plan.view], self.space.box(plan.view))
        elif plan.box is not None:
            self.rules.train(plan.view, plan.box)
        previous = self.ap
        if self.rules.trained:
            self._evaluate()
        current = self.detections[plan.next_view]
        info = self.rules.finish(plan, self.space.views[plan.next_view], current)
        self.actions.append(plan.action)
        if info.timed:
            self.P.append(self.ap)
            self.u.append(int(info.requested))
        r = reward(self.config, self.ap - previous, info.requested)
        if self._returns.update(plan.action, plan.box is not None):
            r -= self.config.return_cost
        terminated = self.time >= self.budget
        truncated = not terminated and self.steps >= self._max_steps
        return self._observation(), r, terminated, truncated, self._info(info)

    # -- views of the state ------------------------------------------------------------------
    def _observation(self) -> Observation:
        assert self.space is not None
        current = self.detections[self.view].above(self.config.detection_threshold)
        image = draw_state(self.space.agent_views[self.view], self.tracked, current, self._scale)
        return observation(
            image,
            self.config.orbit,
            self.view,
            self.time,
            self.budget,
            self.boxed,
            current,
            self.tracker.age,
            self.rules.asked,
        )

    def _info(self, step: StepInfo) -> dict[str, Any]:
        """Gymnasium's info dict: the step's :class:`agent.steps.StepInfo` fields, plus the AP
        ``P``, ``u`` (1 on a request), the interactions so far ``sum_u`` and the scene seed."""
        return {
            **asdict(step),
            "P": self.ap,
            "u": int(step.requested),
            "sum_u": int(sum(self.u)),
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


gym.register(id=ENV_ID, entry_point="agent.env:OrbitEnv")
