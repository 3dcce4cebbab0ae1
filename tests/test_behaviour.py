"""Behaviour statistics: the views an episode visits, and where it asks and stays."""

from typing import Any

import numpy as np
import pytest

from agent.behaviour import behaviour, episode_behaviour, format_behaviour, visited_views
from agent.config import EvalConfig
from agent.evaluate import evaluate
from agent.steps import LEFT, REQUEST, RIGHT, STAY
from orbit.geometry import OrbitConfig
from tests.support.data import space_with_subject_at

ORBIT = OrbitConfig()


def test_moves_follow_the_orbit_and_wrap() -> None:
    actions = [RIGHT, RIGHT, LEFT, STAY, REQUEST, LEFT]
    assert visited_views(0, actions, ORBIT) == [0, 29, 28, 29, 29, 29]
    assert visited_views(29, [LEFT, LEFT], ORBIT) == [29, 0]


def test_asks_and_stays_are_located_on_the_scene() -> None:
    space = space_with_subject_at({0, 1, 2})
    # ask at 0 (visible), stay twice; move to 29 (hidden), ask there, stay; ask again at 29
    actions = [REQUEST, STAY, STAY, RIGHT, REQUEST, STAY, REQUEST]
    ep = episode_behaviour({"actions": actions, "start_view": 0}, space, ORBIT)
    assert ep["counts"] == {"stay": 3, "ask": 3, "left": 0, "right": 1}
    assert (ep["asks"], ep["asks_visible"], ep["asked_views"]) == (3, 1, 2)
    assert (ep["stays"], ep["stays_visible"]) == (3, 2)
    assert ep["stays_after_ask"] == [2, 1, 0]
    assert (ep["visited"], ep["visited_visible"], ep["distinct_views"]) == (7, 4, 2)


@pytest.fixture(scope="module")
def tiny() -> dict[str, Any]:
    config = EvalConfig(strategies=("orbit", "random"), episodes=2, budget=20)
    return evaluate(config, progress=False)


@pytest.mark.slow
def test_real_episodes_are_analysed_from_their_scenes(tiny: dict[str, Any]) -> None:
    from agent.behaviour import scene_loader

    stats = behaviour(tiny, scene_loader(tiny["config"]))
    for name, s in stats.items():
        assert sum(s["action_share"].values()) == pytest.approx(1.0)
        asks = [sum(e["u"]) for e in tiny["strategies"][name]["episodes"]]
        assert s["asks_per_episode"] == pytest.approx(np.mean(asks))
        assert 0.0 <= s["visited_visible"] <= 1.0
    # orbit never stays: every step after the first ask moves to a new view
    assert stats["orbit"]["action_share"]["stay"] == 0.0
    table = format_behaviour(stats)
    assert table.count("\n") == 2 + len(stats) and "| orbit |" in table
