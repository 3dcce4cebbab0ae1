"""The oracle: privileged look-ahead on a copy of the trainee, a reference ceiling for the
evaluation tables, never a strategy that could fly (it reads the simulator's truth)."""

from __future__ import annotations

import numpy as np

from agent.env import OrbitEnv, reward
from agent.observation import Observation
from agent.steps import REQUEST, RIGHT
from trainee.metrics import average_precision


class OraclePolicy:
    """Privileged look-ahead on a copy of the trainee: a reference ceiling, not a strategy.

    It tries asking and moving on a snapshot of the trainee and keeps the better reward summed
    over ``horizon`` steps. A label (asked, or the current track) is followed by the training
    rounds a perfect tracker would give on the next views to the right, using their true boxes:
    a one-step look-ahead is too myopic here, since a single round on a good box can lower AP
    before the next rounds raise it. Without a label, moving is worth nothing. It reads the
    ground truth and the trainee directly, which no deployable policy can.
    """

    name = "oracle"

    def __init__(self, env: OrbitEnv, horizon: int = 3) -> None:
        if horizon < 1:
            raise ValueError(f"oracle horizon must be >= 1, got {horizon}")
        self.env = env
        self.horizon = horizon

    def reset(self, seed: int | None = None) -> None:
        pass

    def _value(self, box: np.ndarray | None, requested: bool) -> float:
        env = self.env
        space, n = env.space, env.space.n_views
        snapshot = env.detector.snapshot()
        try:
            total, ap = 0.0, env.ap
            view, label = env.view, box
            for step in range(self.horizon):
                env.detector.training_round(view, label)
                new = average_precision(env.detector.detect(range(n)), space.boxes)
                total += reward(env.config, new - ap, requested and step == 0)
                ap = new
                view = env.config.orbit.neighbour(view, -1)
                label = space.box(view)
                if label is None:
                    break
            return total
        finally:
            env.detector.restore(snapshot)

    def act(self, observation: Observation) -> int:
        env = self.env
        ask = self._value(env.space.box(env.view), True)
        move = self._value(env.tracked, False) if env.tracked is not None else 0.0
        return REQUEST if ask > move else RIGHT
