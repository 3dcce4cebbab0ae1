"""Guided exploration: the ask-and-stay rule, guided training episodes and warm starts."""

from __future__ import annotations

import csv
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from agent.checkpoint import CheckpointError, load_checkpoint
from agent.config import EnvConfig, TrainConfig
from agent.dqn import QNetwork, margin_loss, td_loss
from agent.env import OrbitEnv
from agent.policies import AskStayPolicy, make_policy
from agent.replay import SequenceReplay
from agent.schedule import guide_for, reset_arguments
from agent.steps import REQUEST, RIGHT, STAY
from agent.train import train
from agent.training_support import to_tensors
from curiosity_cli import main
from scenes.scene import render_space
from scenes.world import SceneConfig
from tests.support.tiny_training import tiny_config


def state(is_tracked: bool) -> dict[str, np.ndarray]:
    image = np.zeros((84, 84, 5), dtype=np.uint8)
    if is_tracked:
        image[30:50, 30:50, 3] = 255
    return {
        "image": image,
        "position": np.zeros(1, dtype=np.float32),
        "time": np.zeros(1, dtype=np.float32),
    }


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
    assert [rule.act(state(t)) for t, _ in script] == [a for _, a in script]
    rule.reset()  # a new episode asks again
    assert rule.act(state(False)) == REQUEST


def test_ask_stay_rule_waits_for_the_gap() -> None:
    rule = make_policy("ask3stay0gap4")
    rule.reset()
    acts = [rule.act(state(False)) for _ in range(11)]
    assert acts == [REQUEST, RIGHT, RIGHT, RIGHT, RIGHT, REQUEST, RIGHT, RIGHT, RIGHT, RIGHT,
                    REQUEST]  # fmt: skip
    with pytest.raises(ValueError, match="asks >= 1"):
        make_policy("ask0stay3gap1")


def test_guides_are_drawn_per_episode_repeatably() -> None:
    names = ("ask2stay20gap10", "ask3stay30gap5")
    assert all(guide_for(TrainConfig(guide_fraction=0.0), e) is None for e in range(50))
    always = TrainConfig(guides=names, guide_fraction=1.0)
    drawn = [guide_for(always, e).name for e in range(60)]
    assert set(drawn) == set(names)
    assert drawn == [guide_for(always, e).name for e in range(60)]
    half = TrainConfig(guides=names, guide_fraction=0.5, seed=3)
    guided = sum(guide_for(half, e) is not None for e in range(400))
    assert 160 < guided < 240


def test_training_scenes_draw_their_decoys_per_episode(env_for_decoys: OrbitEnv) -> None:
    plain = [reset_arguments(TrainConfig(), e) for e in range(40)]
    assert {options["decoys"] for _, options in plain} == {0}
    baited_config = TrainConfig(decoys=(0, 2))
    baited = [reset_arguments(baited_config, e) for e in range(40)]
    assert {options["decoys"] for _, options in baited} == {0, 1, 2}
    assert baited == [reset_arguments(baited_config, e) for e in range(40)]  # repeatable

    # Only the decoys differ: the episode's seeds and obstacles are those of a plain run.
    def without_decoys(arguments: list) -> list:
        return [(seed, {k: v for k, v in o.items() if k != "decoys"}) for seed, o in arguments]

    assert without_decoys(baited) == without_decoys(plain)
    seed, options = next(a for a in baited if a[1]["decoys"] == 2)
    env_for_decoys.reset(seed=seed, options=options)
    scene = SceneConfig(n_obs=options["n_obs"], decoys=2)
    drawn = render_space(scene, options["scene_seed"]).views
    assert np.array_equal(env_for_decoys.space.views, drawn)
    plain_views = render_space(replace(scene, decoys=0), options["scene_seed"]).views
    assert not np.array_equal(env_for_decoys.space.views, plain_views)
    with pytest.raises(ValueError, match="decoys must be a range"):
        TrainConfig(decoys=(2, 1))
    with pytest.raises(ValueError, match=r"decoys must be in \[0, 10\]"):
        TrainConfig(decoys=(0, 11))


@pytest.fixture(scope="module")
def env_for_decoys() -> OrbitEnv:
    return OrbitEnv(EnvConfig(budget=5, max_steps=10))


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"guides": (), "guide_fraction": 0.5}, "guides must name"),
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
    """Two episodes side by side, a checkpoint only at the end, no Rerun recording."""
    base = dict(episodes=2, n_envs=2, budget=8, replay_steps=400, checkpoint_every=10, rerun=False)
    return tiny_config(**{**base, **changes})


@pytest.mark.slow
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

    # One that also reads the coverage starts from it with a zero weight on the new input.
    covered = tiny(init_from=str(first), learning_starts=10_000, coverage_input=True)
    third = load_checkpoint(train(covered, tmp_path / "c", progress=False))
    w, w3 = trained["network"]["lstm.weight_ih_l0"], third["network"]["lstm.weight_ih_l0"]
    assert torch.equal(w3[:, :-1], w) and not w3[:, -1].any()
    with pytest.raises(CheckpointError, match="reads the coverage"):
        train(tiny(init_from=str(tmp_path / "c" / "checkpoint.pt")), tmp_path / "d", progress=False)


def test_a_warm_start_that_does_not_fit_is_refused_naming_the_file(tmp_path: Path) -> None:
    first = train(tiny(episodes=1, n_envs=1), tmp_path / "a", progress=False)
    with pytest.raises(CheckpointError, match=r"checkpoint\.pt: its network has lstm_hidden 16"):
        train(tiny(init_from=str(first), lstm_hidden=32), tmp_path / "b", progress=False)
    with pytest.raises(CheckpointError, match=r"checkpoint\.pt: its network has time_input"):
        train(tiny(init_from=str(first), time_input=False), tmp_path / "d", progress=False)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        train(tiny(init_from=str(tmp_path / "none.pt")), tmp_path / "c", progress=False)


def test_margin_loss_by_hand() -> None:
    # One step, Q = (1, 3, 2, 0), the guide took action 2 (Q 2): the best of Q + margin
    # elsewhere is action 1 at 3 + 0.8, so the loss is 3.8 - 2 = 1.8. Once the guide's action
    # leads every other by the margin it is 0; masked actions do not count.
    q = torch.tensor([[[1.0, 3.0, 2.0, 0.0]]])
    action = torch.tensor([[2]])
    steps = torch.ones(1, 1)
    allowed = torch.ones(1, 1, 4, dtype=torch.bool)
    assert margin_loss(q, action, steps, allowed, 0.8).item() == pytest.approx(1.8)
    leading = torch.tensor([[[1.0, 1.1, 2.0, 0.0]]])
    assert margin_loss(leading, action, steps, allowed, 0.8).item() == pytest.approx(0.0)
    allowed[..., 1] = False  # now action 0 is the best rival: 1.5 + 0.8 - 2
    q[..., 0] = 1.5
    assert margin_loss(q, action, steps, allowed, 0.8).item() == pytest.approx(0.3)
    assert margin_loss(q, action, torch.zeros(1, 1), allowed, 0.8).item() == 0.0


def test_replay_marks_demonstrations_and_reads_older_files(tmp_path: Path) -> None:
    replay = SequenceReplay(100, seq_len=4)
    for episode, demo in ((0, False), (1, True)):
        for t in range(6):
            replay.add(state(t % 2 == 0), RIGHT, 0.0, t == 5, episode_id=episode, demo=demo)
        replay.add_final(state(False), episode_id=episode)
    batch = replay.sample(64, np.random.default_rng(0))
    episode_of = replay.episode[batch["start"]]
    assert (batch["demo"][episode_of == 1] == batch["valid"][episode_of == 1]).all()
    assert not batch["demo"][episode_of == 0].any()
    replay.save(tmp_path / "r.npz")
    older = {k: v for k, v in np.load(tmp_path / "r.npz").items() if k != "demo"}
    np.savez(tmp_path / "old.npz", **older)
    again = SequenceReplay(100, seq_len=4)
    again.load(tmp_path / "old.npz")
    assert not again.demo.any() and again.transitions == replay.transitions


def test_td_loss_adds_the_margin_loss_on_demonstrated_steps() -> None:
    replay = SequenceReplay(100, seq_len=4)
    for t in range(8):
        replay.add(state(True), STAY, 0.1, t == 7, episode_id=0, demo=True)
    replay.add_final(state(True), episode_id=0)
    batch = to_tensors(replay.sample(4, np.random.default_rng(0)))
    net = QNetwork(16)
    plain = td_loss(net, net, batch, 0.99)
    assert td_loss(net, net, batch, 0.99, demo_weight=0.0) == plain
    assert td_loss(net, net, batch, 0.99, demo_weight=1.0) > plain  # the margin is not met yet
    batch["demo"] = torch.zeros_like(batch["demo"])
    assert td_loss(net, net, batch, 0.99, demo_weight=1.0) == plain


def test_cli_stop_after_ends_early_with_a_checkpoint(tmp_path: Path) -> None:
    args = ["train", "--out", str(tmp_path), "--episodes", "3", "--n-envs", "1", "--budget", "4",
            "--fixed-scene", "4242", "--curriculum", "0-0", "--batch", "2", "--seq-len", "4",
            "--learning-starts", "4", "--replay-steps", "200", "--eval-every", "0",
            "--threads", "1", "--no-rerun", "--stop-after", "2"]  # fmt: skip
    assert main(args) == 0
    assert load_checkpoint(tmp_path / "checkpoint.pt")["counters"]["episode"] == 2
