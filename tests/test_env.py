"""The curiosity environment: Algorithm 1's semantics, the time budget, the reward."""

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from agent.config import EnvConfig, tracker_config
from agent.env import ENV_ID, OrbitEnv, reward
from agent.observation import coverage, draw_state
from agent.steps import LEFT, REQUEST, RIGHT, STAY
from orbit.geometry import OrbitConfig
from tests.support.processes import SHARED
from trainee.detector import Detections
from trainee.fast import CenterNetDetector
from trainee.tracker import TrackerConfig


class RecordingDetector(CenterNetDetector):
    """The real fast detector, also noting which training rounds it was asked for."""

    def __init__(self) -> None:
        super().__init__()
        self.rounds: list[tuple[int, np.ndarray | None]] = []

    def training_round(self, view, box):
        self.rounds.append((int(view), None if box is None else np.array(box)))
        return super().training_round(view, box)


@pytest.fixture(scope="module")
def env() -> OrbitEnv:
    return OrbitEnv(EnvConfig(budget=12, max_steps=30), detector=RecordingDetector())


@pytest.mark.slow
def test_registered_and_passes_the_gymnasium_checker() -> None:
    e = gym.make(ENV_ID, config=EnvConfig(budget=5, max_steps=10))
    check_env(e.unwrapped, skip_render_check=True)
    e.close()


def find_start(env: OrbitEnv, seed: int = 3) -> int:
    """A start view whose subject is visible in it and in the next view to the right."""
    env.reset(seed=seed, options={"scene_seed": 77})
    for v in range(30):
        if env.space.box(v) is not None and env.space.box((v - 1) % 30) is not None:
            return v
    raise AssertionError("no visible pair of views")


def test_request_trains_on_the_truth_and_starts_the_tracker(env: OrbitEnv) -> None:
    start = find_start(env)
    obs, info = env.reset(seed=3, options={"scene_seed": 77, "start_view": start})
    env.detector.rounds.clear()
    obs, _r, *_, info = env.step(REQUEST)
    ((view, box),) = env.detector.rounds
    assert view == start and np.allclose(box, env.space.box(start))
    assert info["trained"] and info["u"] == 1 and info["tracked_box"] is not None
    assert obs["image"][..., 3].max() == 255  # the tracked box is drawn in the state


def test_move_trains_on_the_previous_view_then_moves(env: OrbitEnv) -> None:
    start = find_start(env)
    env.reset(seed=3, options={"scene_seed": 77, "start_view": start})
    env.step(REQUEST)
    tracked_before = env.tracked.copy()
    env.detector.rounds.clear()
    obs, _r, _term, _trunc, info = env.step(RIGHT)
    ((view, box),) = env.detector.rounds
    assert view == start and np.allclose(box, tracked_before)  # trained during transit
    assert info["view"] == (start - 1) % 30
    assert obs["position"][0] == pytest.approx(env.config.orbit.azimuth_deg(info["view"]) / 360)
    env.step(LEFT)
    assert env.view == start


def test_coverage_is_the_ring_distance_to_the_nearest_boxed_view() -> None:
    orbit = OrbitConfig()
    assert coverage(orbit, 4, []) == 1.0  # no box yet: as far as the orbit allows
    assert coverage(orbit, 4, [4]) == 0.0
    assert coverage(orbit, 1, [28]) == pytest.approx(3 / 15)  # across view 0, the short way
    assert coverage(orbit, 10, [25, 12]) == pytest.approx(2 / 15)
    assert coverage(orbit, 0, [15]) == 1.0


def test_confidence_and_track_age_follow_the_detector_and_the_track(env: OrbitEnv) -> None:
    start = find_start(env)
    obs, _ = env.reset(seed=3, options={"scene_seed": 77, "start_view": start})
    drawn = env.detections[start].above(env.config.detection_threshold).scores
    assert obs["confidence"][0] == pytest.approx(drawn.max() if len(drawn) else 0.0)
    assert obs["track_age"][0] == 1.0  # nothing tracked
    obs, *_ = env.step(REQUEST)
    limit = env.tracker.config.max_updates
    # The step ends with the tracker's first update, on the operator's own view.
    assert obs["track_age"][0] == pytest.approx(1 / limit)
    for k in range(2, 5):
        obs, *_ = env.step(RIGHT)
        expected = k / limit if env.tracked is not None else 1.0  # ends at 1 with the track
        assert obs["track_age"][0] == pytest.approx(expected)


@pytest.mark.parametrize("count_stays", [True, False])
def test_stays_use_up_the_track_only_when_counted(env: OrbitEnv, count_stays: bool) -> None:
    # Counted (the default), a network that stays on its box for max_updates steps never
    # carries it to another view: run X4 on the real ring. Not counted, the lap is still there.
    config = replace(env.config, tracker=tracker_config(True, count_stays))
    env = OrbitEnv(config, detector=env.detector)
    start = find_start(env)
    env.reset(seed=3, options={"scene_seed": 77, "start_view": start})
    env.step(REQUEST)
    limit = env.tracker.config.max_updates
    for _ in range(limit):
        obs, *_ = env.step(STAY)
    if count_stays:
        assert env.tracked is None and "max_updates" in env.tracker.failure
        assert obs["track_age"][0] == 1.0
        return
    assert env.tracked is not None and obs["track_age"][0] == 0.0
    obs, *_ = env.step(RIGHT)
    if env.tracked is not None:  # the move may lose the subject; then the age is 1
        assert obs["track_age"][0] == pytest.approx(1 / limit)


@pytest.mark.parametrize("check", [True, False])
def test_a_track_from_a_half_hidden_view_ends_where_the_detector_sees_the_whole_subject(
    env: OrbitEnv, check: bool
) -> None:
    # Scene 1007 (seed 1's episode whose P fell from 0.99 to 0.03): at view 11 only a 6 px
    # sliver of the subject shows, at view 10 all 20 px of it. Taught at view 10, the detector
    # sees it whole there; the operator's sliver, tracked back onto view 10, is a part of it.
    env = OrbitEnv(replace(env.config, tracker=tracker_config(check, True)), detector=env.detector)
    env.reset(seed=3, options={"scene_seed": 1007, "start_view": 10})
    for action in (REQUEST, REQUEST, REQUEST, LEFT, REQUEST):
        *_, info = env.step(action)
    sliver = env.space.box(11)
    assert info["view"] == 11 and sliver[2] - sliver[0] < 0.5 * np.ptp(env.space.box(10)[::2])
    assert info["tracked_box"] is not None
    *_, info = env.step(RIGHT)  # trains on the sliver at view 11, then tracks it to view 10
    assert info["view"] == 10 and env.detections[10].scores[0] >= 0.5
    assert (info["tracked_box"] is None) == check and (env.tracked is None) == check
    assert ("a part of the subject" in str(env.tracker.failure)) == check


@pytest.mark.slow
@pytest.mark.parametrize("part_offset", [0.1, 0.0])
def test_a_correct_track_on_the_real_ring_survives_the_detector_s_inflated_boxes(
    tmp_path: Path, part_offset: float
) -> None:
    # The real ring padded to drone scale, start 6, 20 stays that do not use up the track. The
    # detector then sees the dinosaur confidently on the views ahead, with boxes 1.7x the
    # tracked one but centred on it: the whole subject, not a part. Firing on any offset (0.0,
    # the check before part_offset) ended the correct track three views on.
    ring = SHARED / "data" / "rings" / "dino_ring"
    if not ring.is_dir():
        pytest.skip(f"the real photo ring is not on this machine ({ring})")
    from orbit.coco import read_space
    from orbit.space import square_resized

    pad = SHARED / "tools" / "pad_scene.py"
    subprocess.run([sys.executable, str(pad), str(ring), str(tmp_path / "ring"), "3"], check=True)
    space = square_resized(read_space(tmp_path / "ring"), 128)
    tracker = TrackerConfig(count_stays=False, part_offset=part_offset)
    env = OrbitEnv(EnvConfig(budget=240, max_steps=400, tracker=tracker))
    env.reset(seed=0, options={"space": space, "start_view": 6})
    env.step(REQUEST)
    for _ in range(20):
        env.step(STAY)
    held = 0
    while held < 12 and env.tracked is not None:
        env.step(RIGHT)
        held += env.tracked is not None
    if part_offset > 0:
        assert held == 12, env.tracker.failure
    else:
        assert held < 12 and "a part of the subject" in str(env.tracker.failure)


def test_coverage_follows_the_views_trained_with_a_box(env: OrbitEnv) -> None:
    start = find_start(env)
    obs, _ = env.reset(seed=3, options={"scene_seed": 77, "start_view": start})
    assert obs["coverage"][0] == 1.0
    obs, *_ = env.step(REQUEST)
    assert obs["coverage"][0] == 0.0 and env.boxed == {start}
    env.tracker.reset()  # lose the track: the moves below train nothing
    env.rules.tracked = None
    for k in range(1, 4):
        obs, *_ = env.step(RIGHT)
        assert obs["coverage"][0] == pytest.approx(k / 15)
    assert env.boxed == {start}
    env.reset(seed=3, options={"scene_seed": 77, "start_view": start})
    assert env.boxed == set()  # a new episode starts uncovered


def test_asked_tells_a_view_asked_in_vain_from_one_never_asked(env: OrbitEnv) -> None:
    for scene in range(77, 200):  # a scene with a view that hides the subject
        env.reset(seed=3, options={"scene_seed": scene})
        hidden = [v for v in range(30) if env.space.box(v) is None]
        if hidden:
            break
    assert hidden, "no scene hides its subject from any view"
    obs, _ = env.reset(seed=3, options={"scene_seed": scene, "start_view": hidden[0]})
    assert obs["asked"][0] == 1.0
    obs, *_ = env.step(REQUEST)  # answered "not visible": nothing covered, but asked
    assert obs["coverage"][0] == 1.0 and obs["asked"][0] == 0.0
    assert env.rules.asked == {hidden[0]} and env.boxed == set()
    for k in range(1, 3):
        obs, *_ = env.step(RIGHT)
        assert obs["asked"][0] == pytest.approx(k / 15)
    obs, *_ = env.step(LEFT)
    assert obs["asked"][0] == pytest.approx(1 / 15)
    env.reset(seed=3, options={"scene_seed": scene})
    assert env.rules.asked == set()


def test_a_move_back_to_the_view_just_left_costs_when_neither_move_trained() -> None:
    env = OrbitEnv(EnvConfig(budget=12, max_steps=30, return_cost=0.05))
    env.reset(seed=5, options={"scene_seed": 79, "start_view": 4})
    costs = [env.step(a)[1] for a in (LEFT, RIGHT, LEFT, LEFT, RIGHT, STAY, LEFT)]
    # No ask, no track: nothing trains and the AP never moves, so the reward is the cost alone.
    # A stay ends the back-and-forth (the agent cannot choose one with nothing tracked).
    assert costs == pytest.approx([0.0, -0.05, -0.05, 0.0, -0.05, 0.0, 0.0])
    env.step(REQUEST)
    assert env.tracked is not None, "the ask at view 6 of scene 79 started no track"
    # With a track each move trains on the view it leaves: a back-and-forth then costs nothing.
    for action in (RIGHT, LEFT):
        before = env.ap
        _, r, *_ = env.step(action)
        assert r == pytest.approx(reward(env.config, env.ap - before, False))


def test_stay_without_a_track_trains_nothing_and_costs_no_time(env: OrbitEnv) -> None:
    env.reset(seed=4, options={"scene_seed": 78})
    env.detector.rounds.clear()
    for _ in range(5):
        _, r, _term, _trunc, info = env.step(STAY)
        assert not info["trained"] and r == 0.0
    assert env.detector.rounds == [] and env.time == 0 and env.steps == 5
    assert len(env.P) == 1  # no time step has passed


def test_stay_with_a_track_trains_on_the_tracked_box(env: OrbitEnv) -> None:
    start = find_start(env)
    env.reset(seed=3, options={"scene_seed": 77, "start_view": start})
    env.step(REQUEST)
    env.detector.rounds.clear()
    _, _, _, _, info = env.step(STAY)
    assert len(env.detector.rounds) == 1 and env.detector.rounds[0][0] == start
    assert info["time"] == 2


def test_moves_without_a_track_cost_time_but_train_nothing(env: OrbitEnv) -> None:
    env.reset(seed=4, options={"scene_seed": 78})
    env.detector.rounds.clear()
    for _ in range(3):
        _, r, *_ = env.step(RIGHT)
        assert r == 0.0
    assert env.detector.rounds == [] and env.time == 3


def test_budget_ends_the_episode_and_max_steps_truncates_it(env: OrbitEnv) -> None:
    obs, _ = env.reset(seed=5, options={"scene_seed": 79})
    assert obs["time"][0] == 0.0
    for t in range(12):
        obs, _, term, trunc, info = env.step(RIGHT)
        assert term == (t == 11) and not trunc
        assert obs["time"][0] == pytest.approx((t + 1) / 12)  # the budget share spent
    assert len(env.P) == 13 and len(env.u) == 12
    env.reset(seed=5, options={"scene_seed": 79})
    for _s in range(30):
        obs, _, term, trunc, info = env.step(STAY)
    assert trunc and not term and info["steps"] == 30
    assert obs["time"][0] == 0.0  # stays with nothing tracked cost no time


def test_reward_formula_by_hand() -> None:
    cfg = EnvConfig()
    assert reward(cfg, 0.05, False) == pytest.approx(0.8 * 0.5)
    assert reward(cfg, 0.05, True) == pytest.approx(0.8 * 0.5 - 0.2)
    assert reward(cfg, 0.3, False) == pytest.approx(0.8)  # clipped at +1
    assert reward(cfg, -0.5, True) == pytest.approx(-0.8 - 0.2)  # clipped at -1
    assert reward(EnvConfig(w_p=0.5), 0.0, True) == pytest.approx(-0.5)


def test_step_rewards_follow_the_ap_curve(env: OrbitEnv) -> None:
    start = find_start(env)
    env.reset(seed=3, options={"scene_seed": 77, "start_view": start})
    for a in (REQUEST, RIGHT, RIGHT, REQUEST, STAY):
        before = env.ap
        _, r, *_ = env.step(a)
        assert r == pytest.approx(reward(env.config, env.ap - before, a == REQUEST))


def test_same_seed_same_trajectory(env: OrbitEnv) -> None:
    runs = []
    for _ in range(2):
        obs, _ = env.reset(seed=11)
        rng = np.random.default_rng(0)
        trace = [obs["image"].tobytes()]
        for _ in range(10):
            obs, r, *_ = env.step(int(rng.integers(4)))
            trace += [obs["image"].tobytes(), r]
        runs.append((env.scene_seed, trace, list(env.P)))
    assert runs[0] == runs[1]


def test_state_draws_detections_lowest_confidence_first() -> None:
    view = np.zeros((84, 84, 3), dtype=np.uint8)
    dets = Detections(np.array([[10.0, 10, 50, 50], [0, 0, 30, 30]]), np.array([0.9, 0.4]))
    state = draw_state(view, np.array([60.0, 60, 80, 80]), dets, scale=84 / 128)
    assert state[..., 3].max() == 255 and state[45, 45, 3] == 255
    assert state[10, 10, 4] == round(0.9 * 255)  # overlap: the confident box is on top
    assert state[2, 2, 4] == round(0.4 * 255)


def test_bad_action_and_bad_config_are_rejected(env: OrbitEnv) -> None:
    env.reset(seed=1, options={"scene_seed": 80})
    with pytest.raises(ValueError, match="action"):
        env.step(7)
    with pytest.raises(ValueError, match="max_steps"):
        EnvConfig(budget=50, max_steps=10)


def test_an_episode_may_have_its_own_budget(env: OrbitEnv) -> None:
    """Training on several budgets: ``options["budget"]`` sets T (and the time share) for one
    episode; the next episode without it is back to the configured T."""
    obs, _ = env.reset(seed=5, options={"scene_seed": 77, "budget": 4})
    times = [float(obs["time"][0])]
    for _ in range(4):
        obs, _, terminated, truncated, _ = env.step(RIGHT)
        times.append(float(obs["time"][0]))
    assert terminated and not truncated and times == pytest.approx([0, 0.25, 0.5, 0.75, 1.0])
    env.reset(seed=5, options={"scene_seed": 77})
    assert env.budget == env.config.budget
    with pytest.raises(ValueError, match="budget"):
        env.reset(seed=5, options={"scene_seed": 77, "budget": 0})


def test_training_draws_each_episode_budget_repeatably() -> None:
    from agent.config import TrainConfig
    from agent.schedule import reset_arguments

    config = TrainConfig(budgets=(100, 240))
    drawn = [reset_arguments(config, e)[1]["budget"] for e in range(40)]
    assert set(drawn) == {100, 240}
    assert drawn == [reset_arguments(config, e)[1]["budget"] for e in range(40)]
    assert "budget" not in reset_arguments(TrainConfig(), 0)[1]
    # Drawn from a stream of its own: the scenes are the runs' without budgets.
    assert {k: v for k, v in reset_arguments(config, 3)[1].items() if k != "budget"} == (
        reset_arguments(TrainConfig(), 3)[1]
    )
