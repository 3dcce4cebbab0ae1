"""The disagreement baseline: it asks where the detector's best box jumps between views."""

from __future__ import annotations

import numpy as np
import pytest

from agent.config import EnvConfig
from agent.env import OrbitEnv
from agent.policies import DisagreementPolicy, best_detection, make_policy
from agent.steps import REQUEST, RIGHT


def state(best: tuple[int, int, int, int] | None, tracked: bool = False) -> dict:
    """An 84x84 state with a weaker detection everywhere below the best one."""
    image = np.zeros((84, 84, 5), dtype=np.uint8)
    image[60:80, 0:20, 4] = 80
    if best is not None:
        x0, y0, x1, y1 = best
        image[y0:y1, x0:x1, 4] = 200
    if tracked:
        image[30:50, 30:50, 3] = 255
    return {"image": image, "position": np.zeros(1, np.float32), "time": np.zeros(1, np.float32)}


def test_best_detection_is_the_most_confident_box() -> None:
    assert best_detection(state((10, 20, 30, 44))).tolist() == [10, 20, 30, 44]
    empty = state(None)
    empty["image"][..., 4] = 0
    assert best_detection(empty) is None


def test_asks_where_the_best_box_jumps_and_not_where_it_holds() -> None:
    rule = make_policy("disagree0.5")
    assert isinstance(rule, DisagreementPolicy)
    rule.reset(0)
    assert rule.act(state((30, 30, 50, 50))) == REQUEST  # nothing to compare with yet
    assert rule.act(state((30, 30, 50, 50), tracked=True)) == RIGHT
    assert rule.act(state((32, 30, 52, 50))) == RIGHT  # the track ended, the box holds
    assert rule.act(state((60, 5, 80, 25))) == REQUEST  # the box jumped
    assert rule.act(state((60, 5, 80, 25))) == RIGHT  # at most once per view
    assert rule.act(state((61, 5, 81, 25))) == RIGHT


def test_threshold_is_checked_and_named() -> None:
    assert make_policy("disagree0.3").name == "disagree0.3"
    with pytest.raises(ValueError, match="threshold"):
        DisagreementPolicy(1.5)


@pytest.mark.slow
def test_disagreement_runs_an_episode_in_rendered_scenes() -> None:
    """In a real rendered scene with the real trainee it asks, moves, and asks less than
    once per step."""
    env = OrbitEnv(EnvConfig(budget=30))
    rule = make_policy("disagree0.5")
    obs, _ = env.reset(seed=3)
    rule.reset(3)
    actions = []
    for _ in range(30):
        action = rule.act(obs)
        actions.append(action)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    assert actions[0] == REQUEST
    assert 1 <= actions.count(REQUEST) < len(actions) // 2
    assert RIGHT in actions
