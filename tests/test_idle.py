"""The idle rule: back-and-forth moves with nothing tracked, in unit cases and real episodes."""

import numpy as np
import pytest

from agent.behaviour import behaviour, episode_behaviour, scene_loader
from agent.config import EvalConfig
from agent.env import OrbitEnv
from agent.evaluate import PlanItem, evaluate, run_episode
from agent.idle import IdleConfig, IdleWatch, idle_point
from agent.policies import tracked
from agent.steps import LEFT, REQUEST, RIGHT, STAY
from orbit.geometry import OrbitConfig
from tests.support.data import space_with_subject_at


def watch_all(actions: list[int], tracked: list[bool], moves: int = 4) -> list[bool]:
    watch = IdleWatch(IdleConfig(moves=moves))
    return [watch.update(a, t) for a, t in zip(actions, tracked, strict=True)]


def test_alternating_untracked_moves_become_idle_at_the_configured_count() -> None:
    actions = [LEFT, RIGHT, LEFT, RIGHT, LEFT]
    assert watch_all(actions, [False] * 5) == [False, False, False, True, True]
    assert watch_all(actions, [False] * 5, moves=2) == [False, True, True, True, True]
    assert not any(watch_all(actions, [False] * 5, moves=0))


def test_a_track_a_stay_an_ask_or_a_move_onwards_restarts_the_count() -> None:
    # a tracked move trains: the count starts again at the next untracked move
    assert (
        watch_all([LEFT, RIGHT, LEFT, RIGHT, LEFT], [False, False, True, False, False])
        == [False] * 5
    )
    for breaker in (STAY, REQUEST):
        actions = [LEFT, RIGHT, LEFT, breaker, RIGHT, LEFT, RIGHT, LEFT]
        assert watch_all(actions, [False] * 8) == [False] * 7 + [True]
    # two moves the same way are travel, not dithering: the second starts a new run
    actions = [LEFT, RIGHT, RIGHT, LEFT, RIGHT, LEFT]
    assert watch_all(actions, [False] * 6) == [False] * 5 + [True]


def test_idle_point_counts_only_timed_steps() -> None:
    # an untracked stay takes no time; the tracked stay and every move and ask do
    actions = [REQUEST, STAY, STAY, RIGHT, LEFT, RIGHT, LEFT]
    tracked = [False, True, False, False, False, False, False]
    assert idle_point(actions, tracked) == (6, 6)
    assert idle_point(actions[:-1], tracked[:-1]) is None


@pytest.mark.parametrize("moves", [-1, 1])
def test_a_count_that_cannot_mean_back_and_forth_is_refused(moves: int) -> None:
    with pytest.raises(ValueError, match="moves must be 0"):
        IdleConfig(moves=moves)


def test_behaviour_reports_what_followed_the_idle_point() -> None:
    space = space_with_subject_at({0})
    actions = [REQUEST, STAY, RIGHT, LEFT, RIGHT, LEFT, REQUEST, STAY]
    tracked = [False, True, False, False, False, False, False, True]
    p = [0.1, 0.3, 0.4, 0.5, 0.5, 0.5, 0.5, 0.5, 0.8]
    ep = episode_behaviour(
        {"actions": actions, "start_view": 0, "tracked": tracked, "P": p}, space, OrbitConfig()
    )
    # idle after the 4th untracked reversal (action 5, at timed step 6); one ask came after
    assert (ep["idle"], ep["time_after_idle"], ep["asks_after_idle"]) == (1, 2, 1)
    assert ep["ap_change_after_idle"] == pytest.approx(0.3)
    # results written before the tracked flags were logged: unknown, not "never idle"
    old = episode_behaviour({"actions": actions, "start_view": 0}, space, OrbitConfig())
    assert old["idle_known"] == 0


class AskThenDither:
    """Ask, carry the label right until the track is lost, then go back and forth."""

    name = "dither"

    def reset(self, seed: int | None = None) -> None:
        self.asked, self.lost, self.last = False, False, LEFT

    def act(self, observation: dict[str, np.ndarray]) -> int:
        if not self.asked:
            self.asked = True
            return REQUEST
        self.lost = self.lost or not tracked(observation)
        if not self.lost:
            return RIGHT
        self.last = RIGHT if self.last == LEFT else LEFT
        return self.last


def test_a_dithering_episode_trains_nothing_once_idle() -> None:
    config = EvalConfig(episodes=1, budget=40)
    env = OrbitEnv(config.env_config())
    episode = run_episode("dither", env, AskThenDither(), PlanItem(0, 7, 8, 0, scene_seed=7))
    tracked, p = episode["tracked"], episode["P"]
    assert len(tracked) == len(episode["actions"]) == 40
    assert tracked[0] is False and tracked[1] is True  # the ask's box starts the track
    lost = tracked.index(False, 1)
    assert idle_point(episode["actions"], tracked) == (lost + 3, lost + 4)
    assert len(set(p[:lost])) > 1  # the answer and the track trained the detector
    assert len(set(p[lost:])) == 1  # moves with nothing tracked train nothing


@pytest.mark.slow
def test_strategies_that_sweep_the_orbit_are_never_idle() -> None:
    results = evaluate(
        EvalConfig(strategies=("orbit", "jump7"), episodes=2, budget=30), progress=False
    )
    stats = behaviour(results, scene_loader(results["config"]))
    for s in stats.values():
        assert s["idle_episodes"] == 0.0 and s["time_after_idle"] == 0.0
