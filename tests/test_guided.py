"""Guided exploration: the ask-and-stay rule, guided training episodes and warm starts."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import torch

from agent.checkpoint import CheckpointError, load_checkpoint
from agent.env import REQUEST, RIGHT, STAY
from agent.policies import AskStayPolicy, make_policy
from agent.train import TrainConfig, guide_for, train
from curiosity_cli import main


def state(is_tracked: bool) -> dict[str, np.ndarray]:
    image = np.zeros((84, 84, 5), dtype=np.uint8)
    if is_tracked:
        image[30:50, 30:50, 3] = 255
    return {"image": image, "position": np.zeros(1, dtype=np.float32)}


def test_ask_stay_rule_asks_trains_sweeps_and_stops_asking() -> None:
    rule = make_policy("ask2stay3gap2")
    assert isinstance(rule, AskStayPolicy) and rule.name == "ask2stay3gap2"
    rule.reset()
    script = [
        (False, REQUEST),  # nothing asked yet
        (True, STAY), (True, STAY), (True, STAY),  # three rounds on the answer
        (True, RIGHT), (True, RIGHT),  # then sweep on the track
        (False, REQUEST),  # track lost, 2 moves since the ask: the second and last ask
        (False, RIGHT), (False, RIGHT),  # "not visible": nothing to train on
        (False, RIGHT), (False, RIGHT), (False, RIGHT),  # asks used up: never asks again
    ]  # fmt: skip
    assert [rule.act(state(t), {}) for t, _ in script] == [a for _, a in script]
    rule.reset()  # a new episode asks again
    assert rule.act(state(False), {}) == REQUEST


def test_ask_stay_rule_waits_for_the_gap() -> None:
    rule = make_policy("ask3stay0gap4")
    rule.reset()
    acts = [rule.act(state(False), {}) for _ in range(11)]
    assert acts == [REQUEST, RIGHT, RIGHT, RIGHT, RIGHT, REQUEST, RIGHT, RIGHT, RIGHT, RIGHT,
                    REQUEST]  # fmt: skip
    with pytest.raises(ValueError, match="asks >= 1"):
        make_policy("ask0stay3gap1")


def test_guides_are_drawn_per_episode_repeatably() -> None:
    names = ("ask2stay20gap10", "ask3stay30gap5")
    assert all(guide_for(TrainConfig(), e) is None for e in range(50))
    always = TrainConfig(guides=names, guide_fraction=1.0)
    drawn = [guide_for(always, e).name for e in range(60)]
    assert set(drawn) == set(names)
    assert drawn == [guide_for(always, e).name for e in range(60)]
    half = TrainConfig(guides=names, guide_fraction=0.5, seed=3)
    guided = sum(guide_for(half, e) is not None for e in range(400))
    assert 160 < guided < 240


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"guide_fraction": 0.5}, "guides must name"),
        ({"guides": ("oracle",), "guide_fraction": 0.5}, "rule strategies"),
        ({"guides": ("dragon",), "guide_fraction": 0.5}, "unknown strategy 'dragon'"),
        ({"guides": ("jump7",), "guide_fraction": 1.5}, "guide_fraction must be in"),
    ],
)
def test_bad_guides_are_refused(changes: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        TrainConfig(**changes)


@pytest.mark.parametrize(
    ("args", "flag"),
    [(["--guides", "dragon", "--guide-fraction", "1"], "--guides"),
     (["--init-from", "missing.pt", "--episodes", "1"], "--init-from")],
)  # fmt: skip
def test_cli_names_the_bad_option(tmp_path: Path, capsys, args: list[str], flag: str) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["train", "--out", str(tmp_path / "run"), *args])
    assert exit_info.value.code == 2
    assert flag in capsys.readouterr().err


def tiny(**changes: object) -> TrainConfig:
    """Seconds of training on a fixed obstacle-free scene (see tests/test_dqn.py)."""
    base = dict(
        episodes=2, n_envs=2, budget=8, fixed_scene=4242, curriculum=(0, 0), curriculum_spread=0,
        batch=2, seq_len=4, lstm_hidden=16, learning_starts=4, train_every=2,
        target_update_every=3, replay_steps=400, eval_every=0, checkpoint_every=10, threads=1,
        rerun=False,
    )  # fmt: skip
    return TrainConfig(**{**base, **changes})


def test_guided_episodes_follow_the_rule_and_a_warm_start_keeps_the_network(
    tmp_path: Path,
) -> None:
    # Guided episodes are played by the rule alone: one ask, never a random one.
    config = tiny(episodes=4, guides=("ask1stay2gap0",), guide_fraction=1.0)
    first = train(config, tmp_path / "a", progress=False)
    with open(tmp_path / "a" / "train.csv", newline="") as f:
        episodes = list(csv.DictReader(f))
    assert [r["guided"] for r in episodes] == ["1"] * 4
    assert [r["sum_u"] for r in episodes] == ["1"] * 4
    trained = load_checkpoint(first)
    assert trained["counters"]["updates"] > 0

    # A second stage starts from that network; with no updates it ends with it unchanged.
    stage = tiny(init_from=str(first), learning_starts=10_000)
    second = load_checkpoint(train(stage, tmp_path / "b", progress=False))
    assert second["counters"]["updates"] == 0
    for name, value in trained["network"].items():
        assert torch.equal(value, second["network"][name]), name
        assert torch.equal(value, second["target"][name]), name


def test_a_warm_start_that_does_not_fit_is_refused_naming_the_file(tmp_path: Path) -> None:
    first = train(tiny(episodes=1, n_envs=1), tmp_path / "a", progress=False)
    with pytest.raises(CheckpointError, match=r"checkpoint\.pt: its network has lstm_hidden 16"):
        train(tiny(init_from=str(first), lstm_hidden=32), tmp_path / "b", progress=False)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        train(tiny(init_from=str(tmp_path / "none.pt")), tmp_path / "c", progress=False)
