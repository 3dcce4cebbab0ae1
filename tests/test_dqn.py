"""The curiosity agent's DQN: network shapes, learning maths, replay, checkpoints, training."""

from __future__ import annotations

import csv
import dataclasses
import signal
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from agent.agent_policy import AgentPolicy
from agent.checkpoint import (
    CheckpointError,
    load_checkpoint,
    network_from_checkpoint,
    save_checkpoint,
)
from agent.config import EnvConfig, TrainConfig
from agent.dqn import (
    QNetwork,
    double_q_targets,
    latter_half_mask,
    scaled,
    sequence_loss,
    td_loss,
)
from agent.env import OrbitEnv
from agent.policies import make_policy
from agent.replay import SequenceReplay
from agent.steps import LEFT, REQUEST, RIGHT
from agent.train import train, widened
from agent.training_support import ADDED_FIELDS, checkpoint_state, to_tensors
from curiosity_cli import main
from scenes.scene import render_space
from scenes.world import SceneConfig
from tests.support.tiny_training import tiny_config


@pytest.fixture(scope="module")
def net() -> QNetwork:
    torch.manual_seed(0)
    return QNetwork(lstm_hidden=32).eval()


def images(b: int, t: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    image = torch.randint(0, 256, (b, t, 84, 84, 5), dtype=torch.uint8, generator=g)
    return image, torch.rand(b, t, 1, generator=g)


# -- the network ----------------------------------------------------------------------------
def test_shapes(net: QNetwork) -> None:
    image, position = images(2, 3)
    assert net.features(image[:, 0]).shape == (2, 512)
    with torch.no_grad():
        q, (h, c) = net(image, position)
    assert q.shape == (2, 3, 4) and h.shape == c.shape == (1, 2, 32)


def test_features_are_the_convolutions_output() -> None:
    # features() computes the last convolution as a matrix product: it must be that layer.
    torch.manual_seed(1)
    net = QNetwork(lstm_hidden=32)
    image, _ = images(3, 1, seed=2)
    with torch.no_grad():
        nn.init.normal_(net.conv[-2].bias)  # a zero bias would hide a mislaid one
        direct = net.conv(scaled(image[:, 0])).flatten(1)
        torch.testing.assert_close(net.features(image[:, 0]), direct, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(net.features(scaled(image[:, 0])), direct, rtol=1e-5, atol=1e-5)
    assert direct.gt(0).any()  # not all clipped away by the ReLU


def test_stepping_with_the_state_equals_the_whole_sequence(net: QNetwork) -> None:
    # What the policy does step by step is what training computes on a sequence.
    image, position = images(2, 4)
    with torch.no_grad():
        whole, _ = net(image, position)
        state, steps = None, []
        for k in range(4):
            q, state = net(image[:, k : k + 1], position[:, k : k + 1], state)
            steps.append(q)
    torch.testing.assert_close(torch.cat(steps, dim=1), whole, rtol=1e-5, atol=1e-5)


def test_dueling_head_removes_the_mean_advantage(net: QNetwork) -> None:
    image, position = images(2, 3, seed=1)
    with torch.no_grad():
        q, _ = net(image, position)
        feats = net.features(image.reshape(6, 84, 84, 5)).reshape(2, 3, 512)
        out, _ = net.lstm(torch.cat([feats, position], dim=2))
        value, advantage = net.value(out), net.advantage(out)
    torch.testing.assert_close(q.mean(dim=2, keepdim=True), value, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(q - value, advantage - advantage.mean(2, keepdim=True))


# -- learning maths -----------------------------------------------------------------------------
def test_latter_half_mask() -> None:
    assert latter_half_mask(4, 2).tolist() == [[0, 0, 1, 1]] * 2
    assert latter_half_mask(5, 1).tolist() == [[0, 0, 1, 1, 1]]


def test_double_q_targets_by_hand() -> None:
    online = torch.tensor([[1.0, 5.0, 2.0], [3.0, 0.0, 1.0]])  # argmax: 1, 0
    target = torch.tensor([[10.0, 20.0, 30.0], [40.0, 50.0, 60.0]])  # values 20 (not 30), 40
    out = double_q_targets(online, target, torch.tensor([1.0, 2.0]), torch.tensor([0.0, 1.0]), 0.5)
    assert out.tolist() == [1.0 + 0.5 * 20.0, 2.0]  # the second terminated: no bootstrap


def test_sequence_loss_masks_burn_in_and_padding() -> None:
    q = torch.zeros(2, 4, 2, requires_grad=True)
    actions = torch.zeros(2, 4, dtype=torch.long)
    targets = torch.tensor([[9.0, 9.0, 0.5, 3.0], [9.0, 9.0, 2.0, 9.0]])
    valid = torch.tensor([[1.0, 1.0, 1.0, 1.0], [1.0, 1.0, 1.0, 0.0]])
    # Trained: (0, 2) 0.5 -> 0.125, (0, 3) 3 -> 2.5, (1, 2) 2 -> 1.5; mean 4.125 / 3.
    loss = sequence_loss(q, actions, targets, valid)
    assert loss.item() == pytest.approx(4.125 / 3)
    loss.backward()
    assert q.grad[:, :2].abs().sum() == 0 and q.grad[1, 3].abs().sum() == 0
    # A sequence starting at its episode's start is trained on every valid step.
    exact = sequence_loss(q, actions, targets, valid, torch.tensor([False, True]))
    assert exact.item() == pytest.approx((0.125 + 2.5 + 8.5 + 8.5 + 1.5) / 5)


# -- replay ----------------------------------------------------------------------------------
def obs_of(episode: int, step: int) -> dict[str, np.ndarray]:
    """An observation that says which episode and step it is."""
    image = np.zeros((84, 84, 5), dtype=np.uint8)
    image[0, 0, :2] = (episode + 1, step)
    return {
        "image": image,
        "position": np.array([step / 100], dtype=np.float32),
        "time": np.array([step / 200], dtype=np.float32),
        "coverage": np.array([1 - step / 300], dtype=np.float32),
        "confidence": np.array([step / 400], dtype=np.float32),
        "track_age": np.array([1 - step / 500], dtype=np.float32),
        "asked": np.array([1 - step / 600], dtype=np.float32),
    }


def fill(replay: SequenceReplay, lengths: list[int], first_id: int = 0) -> None:
    for e, n in enumerate(lengths, start=first_id):
        for t in range(n):
            replay.add(obs_of(e, t), t % 4, float(e * 100 + t), t == n - 1, episode_id=e)
        replay.add_final(obs_of(e, n), episode_id=e)


@pytest.mark.parametrize("capacity", [200, 37])  # 37: the ring has wrapped
def test_sampled_sequences_stay_in_their_episode(capacity: int) -> None:
    replay = SequenceReplay(capacity, seq_len=6)
    fill(replay, [3, 9, 1, 14, 5, 7, 2, 11])
    batch = replay.sample(256, np.random.default_rng(0))
    assert batch["obs"].shape == (256, 7, 84, 84, 5) and batch["valid"].shape == (256, 6)
    for b in range(256):
        ep0, step0 = batch["obs"][b, 0, 0, 0, :2].astype(int)
        assert bool(batch["exact_start"][b]) == (step0 == 0)
        n_valid = int(batch["valid"][b].sum())
        assert batch["valid"][b, :n_valid].all()  # valid steps come first, padding after
        for k in range(n_valid + 1):  # each valid step and its next observation
            assert tuple(batch["obs"][b, k, 0, 0, :2]) == (ep0, step0 + k)
        for k in range(n_valid):
            e = ep0 - 1
            assert batch["reward"][b, k] == e * 100 + step0 + k
            assert batch["action"][b, k] == (step0 + k) % 4
        assert not batch["obs"][b, n_valid + 1 :].any()  # no other episode leaks in
        # Termination only on an episode's last transition.
        if batch["done"][b].any():
            assert batch["done"][b, n_valid - 1] == 1 and batch["done"][b].sum() == 1


def test_replay_state_round_trip(tmp_path: Path) -> None:
    replay = SequenceReplay(40, seq_len=4)
    fill(replay, [6, 8, 12, 9, 7])
    replay.save(tmp_path / "replay.npz", {"token": np.array("abc")})
    again = SequenceReplay(40, seq_len=4)
    extra = again.load(tmp_path / "replay.npz")
    assert str(extra["token"]) == "abc" and (again.pos, again.size) == (replay.pos, replay.size)
    a, b = (r.sample(32, np.random.default_rng(5)) for r in (replay, again))
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    fill(replay, [3], first_id=9)
    fill(again, [3], first_id=9)  # both go on identically after the round trip
    np.testing.assert_array_equal(replay.episode, again.episode)
    with pytest.raises(ValueError, match="does not fit"):
        SequenceReplay(41, seq_len=4).load(tmp_path / "replay.npz")


def test_stored_states_replay_what_the_acting_network_remembered(net: QNetwork) -> None:
    # R2D2: a run sampled mid-episode starts from the acting LSTM state, so the network sees
    # there exactly the Q values it computed while acting, not those of a fresh start.
    replay = SequenceReplay(200, seq_len=4, state_size=32)
    with pytest.raises(ValueError, match="keeps LSTM states"):
        replay.add(obs_of(0, 0), 0, 0.0, False, episode_id=0)
    acted = {}
    for e, n in enumerate([9, 12]):
        state = None
        for t in range(n):
            o = obs_of(e, t)
            image = torch.from_numpy(o["image"])[None, None]
            with torch.no_grad():
                zeros = torch.zeros(1, 1, 32)
                h, c = (zeros, zeros) if state is None else state
                q, state = net(image, torch.from_numpy(o["position"])[None, None], (h, c))
            acted[(e, t)] = q[0, 0]
            replay.add(o, t % 4, 0.0, t == n - 1, e, state=(h[0, 0].numpy(), c[0, 0].numpy()))
        replay.add_final(obs_of(e, n), episode_id=e)
    batch = replay.sample(64, np.random.default_rng(1))
    tensors = to_tensors(batch)
    state = (tensors["state_h"][None], tensors["state_c"][None])
    with torch.no_grad():
        q, _ = net(tensors["obs"], tensors["position"], state)
        fresh, _ = net(tensors["obs"], tensors["position"])
    mid = 0
    for b in range(64):
        ep0, step0 = batch["obs"][b, 0, 0, 0, :2].astype(int)
        mid += step0 > 0
        for k in range(int(batch["valid"][b].sum())):
            torch.testing.assert_close(q[b, k], acted[(ep0 - 1, step0 + k)])
        if step0 > 0:
            assert not torch.allclose(fresh[b, 0], q[b, 0])  # zeros would be another state
        else:
            assert not batch["state_h"][b].any()  # an episode starts from the zero state
    assert mid > 0
    loss = td_loss(net, net, tensors, 0.99)
    assert torch.isfinite(loss) and loss != td_loss(net, net, to_tensors(
        {k: v for k, v in batch.items() if not k.startswith("state_")}), 0.99)  # fmt: skip


def test_files_from_before_stored_states_still_load(tmp_path: Path) -> None:
    replay = SequenceReplay(40, seq_len=4)
    fill(replay, [6, 8])
    old = {k: v for k, v in replay.state_dict().items() if not k.startswith("state_")}
    old["meta"] = old["meta"][:4]  # the meta of a replay file written before stored states
    again = SequenceReplay(40, seq_len=4)
    again.load_state_dict(old)
    np.testing.assert_array_equal(again.image, replay.image)
    with pytest.raises(ValueError, match="LSTM state 0 does not fit"):
        SequenceReplay(40, seq_len=4, state_size=8).load_state_dict(old)


def test_td_loss_runs_on_a_replay_batch(net: QNetwork) -> None:
    replay = SequenceReplay(100, seq_len=4)
    fill(replay, [5, 7])
    batch = to_tensors(replay.sample(3, np.random.default_rng(0)))
    loss = td_loss(net, net, batch, 0.99)
    assert loss.ndim == 0 and torch.isfinite(loss)


def test_a_time_aware_network_reads_the_time_and_learns_from_the_replayed_time(
    tmp_path: Path, net: QNetwork
) -> None:
    image, position = images(2, 3)
    early, late = torch.zeros(2, 3, 1), torch.ones(2, 3, 1)
    torch.manual_seed(1)
    timed = QNetwork(lstm_hidden=32, time_input=True).eval()
    with torch.no_grad():
        with pytest.raises(ValueError, match="time="):
            timed(image, position)
        assert not torch.allclose(timed(image, position, None, early)[0],
                                  timed(image, position, None, late)[0])  # fmt: skip
        # The paper's network has no such input: the time changes nothing.
        torch.testing.assert_close(net(image, position, None, early)[0],
                                   net(image, position, None, late)[0])  # fmt: skip
    replay = SequenceReplay(100, seq_len=4)
    fill(replay, [5, 7])
    batch = replay.sample(8, np.random.default_rng(0))
    steps = batch["obs"][..., 0, 0, 1].astype(np.float32)  # obs_of writes each step's index
    np.testing.assert_allclose(batch["time"][..., 0], np.where(steps > 0, steps / 200, 0.0))
    tensors = to_tensors(batch)
    loss = td_loss(timed, timed, tensors, 0.99)
    assert torch.isfinite(loss)
    loss.backward()
    assert timed.lstm.weight_ih_l0.grad[:, -1].abs().sum() > 0  # the time column is trained

    # A checkpoint says by its LSTM's width which inputs the network reads.
    save_checkpoint({"format": "curiosity-dqn/1", "lstm_hidden": 32,
                     "network": timed.state_dict()}, tmp_path / "t.pt")  # fmt: skip
    policy = AgentPolicy.from_checkpoint(tmp_path / "t.pt")
    assert policy.network.time_input
    o = obs_of(0, 3)
    with torch.no_grad():
        direct, _ = timed(torch.from_numpy(o["image"])[None, None],
                          torch.from_numpy(o["position"])[None, None], None,
                          torch.from_numpy(o["time"])[None, None])  # fmt: skip
    np.testing.assert_allclose(policy.q_values(o), direct[0, 0].numpy(), rtol=1e-6)


def test_a_coverage_aware_network_reads_the_coverage_and_starts_from_a_network_without_it(
    tmp_path: Path,
) -> None:
    image, position = images(2, 3)
    time, near, far = torch.rand(2, 3, 1), torch.zeros(2, 3, 1), torch.ones(2, 3, 1)
    with pytest.raises(ValueError, match="after the time"):
        QNetwork(lstm_hidden=32, coverage_input=True)
    torch.manual_seed(2)
    timed = QNetwork(lstm_hidden=32, time_input=True).eval()
    covered = QNetwork(lstm_hidden=32, time_input=True, coverage_input=True).eval()
    assert covered.lstm.weight_ih_l0.shape[1] == timed.lstm.weight_ih_l0.shape[1] + 1
    with torch.no_grad():
        with pytest.raises(ValueError, match="coverage="):
            covered(image, position, None, time)
        assert not torch.allclose(covered(image, position, None, time, near)[0],
                                  covered(image, position, None, time, far)[0])  # fmt: skip
        # Widened from the time-aware network, it acts exactly as that one, at any coverage.
        covered.load_state_dict(widened(timed, covered))
        for c in (near, far):
            torch.testing.assert_close(covered(image, position, None, time, c)[0],
                                       timed(image, position, None, time)[0])  # fmt: skip

    replay = SequenceReplay(100, seq_len=4)
    fill(replay, [5, 7])
    batch = replay.sample(8, np.random.default_rng(0))
    steps = batch["obs"][..., 0, 0, 1].astype(np.float32)
    np.testing.assert_allclose(batch["coverage"][..., 0], np.where(steps > 0, 1 - steps / 300, 1))
    loss = td_loss(covered, covered, to_tensors(batch), 0.99)
    loss.backward()
    assert covered.lstm.weight_ih_l0.grad[:, -1].abs().sum() > 0  # the coverage column learns

    save_checkpoint({"format": "curiosity-dqn/1", "lstm_hidden": 32,
                     "network": covered.state_dict()}, tmp_path / "c.pt")  # fmt: skip
    policy = AgentPolicy.from_checkpoint(tmp_path / "c.pt")
    assert policy.network.time_input and policy.network.coverage_input
    o = obs_of(0, 3)
    with torch.no_grad():
        direct, _ = covered(*(torch.from_numpy(o[k])[None, None]
                              for k in ("image", "position")), None,
                            torch.from_numpy(o["time"])[None, None],
                            torch.from_numpy(o["coverage"])[None, None])  # fmt: skip
    np.testing.assert_allclose(policy.q_values(o), direct[0, 0].numpy(), rtol=1e-6)


def test_a_trainee_aware_network_reads_confidence_and_track_age(tmp_path: Path) -> None:
    image, position = images(2, 3)
    time, cover = torch.rand(2, 3, 1), torch.rand(2, 3, 1)
    with pytest.raises(ValueError, match="after the coverage"):
        QNetwork(lstm_hidden=32, time_input=True, trainee_input=True)
    torch.manual_seed(3)
    covered = QNetwork(lstm_hidden=32, time_input=True, coverage_input=True).eval()
    aware = QNetwork(32, time_input=True, coverage_input=True, trainee_input=True).eval()
    assert aware.input_width() == covered.input_width() + 2
    low, high = torch.zeros(2, 3, 1), torch.ones(2, 3, 1)
    with torch.no_grad():
        with pytest.raises(ValueError, match="confidence="):
            aware(image, position, None, time, cover)
        unsure = aware(image, position, None, time, cover, low, low)[0]
        assert not torch.allclose(unsure, aware(image, position, None, time, cover, high, low)[0])
        aware.load_state_dict(widened(covered, aware))  # acts as the network it starts from
        for c, a in ((low, high), (high, low)):
            torch.testing.assert_close(aware(image, position, None, time, cover, c, a)[0],
                                       covered(image, position, None, time, cover)[0])  # fmt: skip

    replay = SequenceReplay(100, seq_len=4)
    fill(replay, [5, 7])
    batch = replay.sample(8, np.random.default_rng(1))
    steps = batch["obs"][..., 0, 0, 1].astype(np.float32)
    seen = steps > 0  # past a run's end: no detection, no track
    np.testing.assert_allclose(batch["confidence"][..., 0], np.where(seen, steps / 400, 0))
    np.testing.assert_allclose(batch["track_age"][..., 0], np.where(seen, 1 - steps / 500, 1))
    torch.manual_seed(4)
    fresh = QNetwork(32, time_input=True, coverage_input=True, trainee_input=True)
    td_loss(fresh, fresh, to_tensors(batch), 0.99).backward()
    assert fresh.lstm.weight_ih_l0.grad[:, -2:].abs().sum() > 0  # both columns learn

    save_checkpoint({"format": "curiosity-dqn/1", "lstm_hidden": 32,
                     "network": fresh.state_dict()}, tmp_path / "t.pt")  # fmt: skip
    assert AgentPolicy.from_checkpoint(tmp_path / "t.pt").network.trainee_input


def test_an_asked_aware_network_reads_the_asked_distance(tmp_path: Path) -> None:
    image, position = images(2, 3)
    time, cover, conf, age = (torch.rand(2, 3, 1) for _ in range(4))
    with pytest.raises(ValueError, match="after the trainee"):
        QNetwork(lstm_hidden=32, time_input=True, coverage_input=True, asked_input=True)
    torch.manual_seed(5)
    aware = QNetwork(32, time_input=True, coverage_input=True, trainee_input=True).eval()
    asked = QNetwork(32, True, True, True, asked_input=True).eval()
    assert asked.input_width() == aware.input_width() + 1
    near, far = torch.zeros(2, 3, 1), torch.ones(2, 3, 1)
    with torch.no_grad():
        with pytest.raises(ValueError, match="asked="):
            asked(image, position, None, time, cover, conf, age)
        inputs = (image, position, None, time, cover, conf, age)
        assert not torch.allclose(asked(*inputs, near)[0], asked(*inputs, far)[0])
        asked.load_state_dict(widened(aware, asked))  # acts as the network it starts from
        for a in (near, far):
            torch.testing.assert_close(asked(*inputs, a)[0], aware(*inputs)[0])

    replay = SequenceReplay(100, seq_len=4)
    fill(replay, [5, 7])
    batch = replay.sample(8, np.random.default_rng(2))
    steps = batch["obs"][..., 0, 0, 1].astype(np.float32)
    np.testing.assert_allclose(batch["asked"][..., 0], np.where(steps > 0, 1 - steps / 600, 1))
    torch.manual_seed(6)
    fresh = QNetwork(32, True, True, True, asked_input=True)
    td_loss(fresh, fresh, to_tensors(batch), 0.99).backward()
    assert fresh.lstm.weight_ih_l0.grad[:, -1].abs().sum() > 0  # its column learns

    save_checkpoint({"format": "curiosity-dqn/1", "lstm_hidden": 32,
                     "network": fresh.state_dict()}, tmp_path / "a.pt")  # fmt: skip
    loaded = AgentPolicy.from_checkpoint(tmp_path / "a.pt").network
    assert loaded.asked_input and loaded.trainee_input


# -- checkpoints and the policy ----------------------------------------------------------------
def test_checkpoint_round_trip_and_policy(tmp_path: Path, net: QNetwork) -> None:
    optimizer = torch.optim.Adam(net.parameters())
    counters = {"episode": 3, "env_steps": 7, "updates": 1, "credit": 0}
    state = checkpoint_state(
        net, net, optimizer, counters, np.random.default_rng(0), tiny_config(), "id"
    )
    save_checkpoint(state, tmp_path / "c.pt")
    loaded = network_from_checkpoint(load_checkpoint(tmp_path / "c.pt"), tmp_path / "c.pt")
    for (k, a), b in zip(net.state_dict().items(), loaded.state_dict().values(), strict=True):
        assert torch.equal(a, b), k
    policy = AgentPolicy.from_checkpoint(tmp_path / "c.pt")
    assert policy.name == "agent"
    obs = [obs_of(0, t) for t in range(3)]
    policy.reset()
    first = [policy.q_values(o) for o in obs]
    policy.reset()  # a new episode starts from the zero state again
    again = [policy.q_values(o) for o in obs]
    np.testing.assert_array_equal(np.array(first), np.array(again))
    assert policy.act(obs[0]) in range(4)


def test_malformed_checkpoints_are_rejected_naming_the_file(tmp_path: Path) -> None:
    text = tmp_path / "notes.pt"
    text.write_text("not a checkpoint")
    with pytest.raises(CheckpointError, match=r"notes\.pt: not a readable"):
        load_checkpoint(text)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(2)}, other)
    with pytest.raises(CheckpointError, match=r"other\.pt: not a curiosity checkpoint"):
        AgentPolicy.from_checkpoint(other)
    code = tmp_path / "code.pt"
    torch.save({"format": "curiosity-dqn/1", "obj": Path("x")}, code)
    with pytest.raises(CheckpointError, match=r"code\.pt"):  # weights_only refuses objects
        load_checkpoint(code)
    wrong = tmp_path / "wrong.pt"
    torch.save({"format": "curiosity-dqn/1", "lstm_hidden": 8, "network": {"x": torch.ones(1)}},
               wrong)  # fmt: skip
    with pytest.raises(CheckpointError, match=r"wrong\.pt: 'network' does not fit"):
        AgentPolicy.from_checkpoint(wrong)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")


# -- training ----------------------------------------------------------------------------------
def rows(out: Path, log: str = "train") -> list[dict[str, str]]:
    with open(out / f"{log}.csv", newline="") as f:
        return [{k: v for k, v in r.items() if k != "steps_per_s"} for r in csv.DictReader(f)]


@pytest.mark.slow
@pytest.mark.parametrize("stored_state", [False, True])
def test_resume_after_ctrl_c_continues_exactly(
    tmp_path: Path, monkeypatch, stored_state: bool
) -> None:
    # checkpoint_every=3 so that the stop writes a checkpoint off schedule; it comes right
    # after the evaluation at episode 2, which the resumed log must keep
    config = tiny_config(
        checkpoint_every=3, stored_state=stored_state, eval_every=2, eval_episodes=1,
        averages=(0.9,),
    )  # fmt: skip
    straight = torch.load(train(config, tmp_path / "a", progress=False), weights_only=True)

    calls = {"n": 0}
    real_step = OrbitEnv.step
    third = sum(int(r["steps"]) for r in rows(tmp_path / "a")[:2]) + 2

    def step(self, action):  # Ctrl-C in the middle of the third episode
        calls["n"] += 1
        if calls["n"] == third:
            signal.raise_signal(signal.SIGINT)
        return real_step(self, action)

    monkeypatch.setattr(OrbitEnv, "step", step)
    stopped = torch.load(train(config, tmp_path / "b", progress=False), weights_only=True)
    assert stopped["counters"]["episode"] == 2  # the interrupted episode is redone on resume
    monkeypatch.setattr(OrbitEnv, "step", real_step)
    resumed = torch.load(train(config, tmp_path / "b", resume=True, progress=False),
                         weights_only=True)  # fmt: skip

    assert resumed["counters"] == straight["counters"] and straight["counters"]["updates"] > 0
    pairs = {key: (straight[key], resumed[key]) for key in ("network", "target")}
    pairs["average"] = (straight["averaged"]["0.9"], resumed["averaged"]["0.9"])
    for key, (theirs, ours) in pairs.items():
        for name, value in theirs.items():
            assert torch.equal(value, ours[name]), (key, name)
    for a, b in zip(straight["optimizer"]["state"].values(),
                    resumed["optimizer"]["state"].values(), strict=True):  # fmt: skip
        assert all(torch.equal(a[k], b[k]) for k in a)
    assert rows(tmp_path / "a") == rows(tmp_path / "b")
    assert rows(tmp_path / "a", "eval") == rows(tmp_path / "b", "eval")
    assert [r["episode"] for r in rows(tmp_path / "b", "eval")] == ["2", "4"]
    assert (tmp_path / "b" / "train.rrd").stat().st_size > 0
    with pytest.raises(CheckpointError, match="different configuration"):
        train(dataclasses.replace(config, lr=1e-3), tmp_path / "b", resume=True, progress=False)
    with pytest.raises(FileExistsError):
        train(config, tmp_path / "b", progress=False)


def test_a_run_killed_between_its_replay_and_its_checkpoint_resumes(tmp_path: Path) -> None:
    # What a kill in the middle of a checkpoint leaves: the replay the checkpoint on disk
    # names moved aside, and a newer round's replay already written in its place.
    config = tiny_config(episodes=3)
    train(config, tmp_path, progress=False, stop_after=2)
    replay, previous = tmp_path / "replay.npz", tmp_path / "replay.previous.npz"
    replay.rename(previous)
    with np.load(previous) as arrays:
        newer = {k: arrays[k] for k in arrays.files}
    newer["token"] = np.array("episode-3-steps-15")
    np.savez(replay, **newer)
    resumed = torch.load(train(config, tmp_path, resume=True, progress=False),
                         weights_only=True)  # fmt: skip
    assert resumed["counters"]["episode"] == 3
    assert not previous.exists()
    with np.load(replay) as arrays:
        assert str(arrays["token"]) == resumed["replay_token"]


@pytest.mark.slow
def test_a_run_from_before_added_fields_resumes_as_it_was(tmp_path: Path) -> None:
    # A checkpoint written before TrainConfig.stored_state, time_input, decoys and the guided
    # defaults existed trained without them: `curiosity train --resume` goes on that way, not
    # with today's defaults.
    old = {"stored_state": False, "time_input": False, "guides": (), "guide_fraction": 0.0}
    path = train(tiny_config(episodes=1, **old), tmp_path, progress=False)
    state = torch.load(path, weights_only=True)
    for name in ADDED_FIELDS:
        del state["config"][name]
    save_checkpoint(state, path)
    assert main(["train", "--out", str(tmp_path), "--resume", "--episodes", "2"]) == 0
    resumed = torch.load(path, weights_only=True)
    assert resumed["counters"]["episode"] == 2
    assert {k: resumed["config"][k] for k in old} == old
    assert tuple(resumed["config"]["decoys"]) == (0, 0)
    assert resumed["config"]["part_offset"] == 0.0  # the part check as it was then
    with pytest.raises(CheckpointError, match="stored_state"):
        train(tiny_config(episodes=2), tmp_path, resume=True, progress=False)


def episode_returns(env: OrbitEnv, policy, space, seeds: range) -> list[float]:
    out = []
    for seed in seeds:
        obs, _ = env.reset(seed=seed, options={"space": space})
        policy.reset(seed=seed)
        total, done = 0.0, False
        while not done:
            obs, r, terminated, truncated, _info = env.step(policy.act(obs))
            total, done = total + r, terminated or truncated
        out.append(total)
    return out


@pytest.mark.slow
def test_training_beats_random_on_an_easy_scene(tmp_path: Path) -> None:
    # Scene 4242 without obstacles, with w_p = 0.2: a request costs 0.8 while the learning
    # reward of a step is at most 0.2, so every request loses and the best policy never asks,
    # whatever the trainee learns. A random policy asks a quarter of the time. The agent must
    # learn not to.
    config = tiny_config(
        episodes=20, n_envs=2, budget=10, batch=8, seq_len=8, lstm_hidden=64, lr=1e-3, w_p=0.2,
        learning_starts=60, train_every=2, target_update_every=25, epsilon_fraction=0.6,
        replay_steps=2000, checkpoint_every=1000, rerun=False,
    )  # fmt: skip
    agent = AgentPolicy.from_checkpoint(train(config, tmp_path, progress=False))
    env = OrbitEnv(config.env_config())
    space = render_space(SceneConfig(n_obs=(0, 0)), 4242)
    seeds = range(100, 104)
    learned = np.mean(episode_returns(env, agent, space, seeds))
    random = np.mean(episode_returns(env, make_policy("random"), space, seeds))
    assert random < -0.3  # the task is what the comment says
    assert learned > random + 0.3


def test_train_flags_come_from_the_config() -> None:
    """Each flag's help shows TrainConfig's own default, and only the flags given are passed on
    (the rest keep the stored configuration on --resume)."""
    import argparse

    from agent.cli import TRAIN_FLAGS, add_train_arguments
    from orbit.cli_args import given_values

    parser = argparse.ArgumentParser()
    add_train_arguments(parser)
    helps = {a.dest: " ".join(a.help.split()) for a in parser._actions if a.help}
    defaults = TrainConfig()
    for name in TRAIN_FLAGS:
        value = getattr(defaults, name)
        if isinstance(value, tuple):
            sep = "-" if len(value) == 2 and all(isinstance(v, int) for v in value) else ","
            shown = sep.join(map(str, value)) or "none"
        elif isinstance(value, bool):
            shown = "yes" if value else "no"
        else:
            shown = "none" if value is None else str(value)
        assert helps[name].endswith(f"(default {shown})"), name
    args = parser.parse_args(["--out", "x", "--episodes", "7", "--curriculum", "3-9"])
    assert given_values(args, TRAIN_FLAGS) == {"episodes": 7, "curriculum": (3, 9)}


def test_cli_refuses_to_overwrite_a_run(tmp_path: Path) -> None:
    (tmp_path / "checkpoint.pt").write_bytes(b"")
    with pytest.raises(SystemExit):
        main(["train", "--out", str(tmp_path), "--episodes", "1"])
    with pytest.raises(SystemExit):
        main(["train", "--out", str(tmp_path), "--resume"])  # not a checkpoint


def test_stay_is_masked_where_nothing_is_tracked() -> None:
    from agent.dqn import allowed_actions, double_q_targets, masked

    images = torch.zeros(2, 84, 84, 5, dtype=torch.uint8)
    images[1, 10:20, 10:20, 3] = 255  # a tracked box in the second state
    allowed = allowed_actions(images)
    assert allowed.tolist() == [[False, True, True, True], [True, True, True, True]]
    q = torch.tensor([[5.0, -1.0, -2.0, -3.0], [5.0, -1.0, -2.0, -3.0]])
    assert masked(q, allowed).argmax(dim=1).tolist() == [1, 0]
    # The double-Q target takes the online argmax among allowed actions only:
    # state 0 must value action 1 (-1 in the target net), not the masked stay (+5).
    target_q = torch.tensor([[5.0, -1.0, 0.0, 0.0], [5.0, -1.0, 0.0, 0.0]])
    t = double_q_targets(q, target_q, torch.zeros(2), torch.zeros(2), 0.5, allowed)
    assert t.tolist() == [-0.5, 2.5]


@pytest.mark.slow
def test_the_policy_never_asks_twice_at_a_view_without_moving() -> None:
    # A network that always values asking highest, then moving right, in the real environment
    # on a real scene: it asks once at each view and moves on; with repeat_asks it only asks.
    torch.manual_seed(0)
    eager = QNetwork(lstm_hidden=16).eval()
    with torch.no_grad():
        eager.advantage.weight.zero_()
        eager.advantage.bias.copy_(torch.tensor([1.0, 3.0, 0.0, 2.0]))  # stay, ask, L, R
    env = OrbitEnv(EnvConfig(budget=40, max_steps=80))

    def actions(policy: AgentPolicy) -> list[int]:
        obs, _ = env.reset(seed=1, options={"scene_seed": 77, "n_obs": (12, 12)})
        policy.reset(seed=1)
        done = False
        while not done:
            obs, _, terminated, truncated, _info = env.step(policy.act(obs))
            done = terminated or truncated
        return env.actions

    masked_run = actions(AgentPolicy(eager))
    moves = [i for i, a in enumerate(masked_run) if a in (LEFT, RIGHT)] + [len(masked_run)]
    asks = [i for i, a in enumerate(masked_run) if a == REQUEST]
    assert asks and moves[0] < len(masked_run)  # it asked and moved: the test is not vacuous
    # Between two moves there is at most one ask.
    spans = zip([-1, *moves], moves, strict=False)
    assert all(sum(m0 < i < m1 for i in asks) <= 1 for m0, m1 in spans)
    assert set(actions(AgentPolicy(eager, repeat_asks=True))) == {REQUEST}


@pytest.mark.slow
@pytest.mark.parametrize("confidence", [0.0, 0.5, 1.0])
def test_the_lap_guard_asks_after_a_lap_of_moves_with_nothing_tracked(confidence: float) -> None:
    # A network that always values moving right highest, then asking, in the real environment:
    # alone it circles and never asks. With the guard it asks after `lap` moves in a row with
    # nothing tracked: anywhere until a box comes, then only where the best detection is below
    # `confidence` (0: never again; 1: at any view), and at no other time.
    from agent.idle import LapGuard

    torch.manual_seed(0)
    circler = QNetwork(lstm_hidden=16).eval()
    with torch.no_grad():
        circler.advantage.weight.zero_()
        circler.advantage.bias.copy_(torch.tensor([0.0, 1.0, -1.0, 2.0]))  # stay, ask, L, R
    env = OrbitEnv(EnvConfig(budget=40, max_steps=80))
    lap = 6

    def run(policy: AgentPolicy) -> tuple[list[int], list[bool], list[float]]:
        obs, _ = env.reset(seed=1, options={"scene_seed": 77, "n_obs": (12, 12)})
        policy.reset(seed=1)
        done, tracked, best = False, [], []
        while not done:
            tracked.append(bool(obs["image"][..., 3].any()))
            best.append(obs["image"][..., 4].max() / 255)
            obs, _, terminated, truncated, _info = env.step(policy.act(obs))
            done = terminated or truncated
        return list(env.actions), tracked, best

    alone, _, _ = run(AgentPolicy(circler, guard=LapGuard(moves=0)))
    assert REQUEST not in alone and set(alone) == {RIGHT}
    actions, tracked, best = run(AgentPolicy(circler, guard=LapGuard(lap, confidence)))
    asks = [i for i, a in enumerate(actions) if a == REQUEST]
    assert asks and asks[0] == lap
    boxed_at = tracked.index(True)  # the test needs an answered ask and idle laps after it
    assert sum(not t for t in tracked[boxed_at:]) > lap
    if confidence in (0.0, 1.0):  # never again after the box, or after every idle lap
        assert (max(asks) > boxed_at) == (confidence == 1.0)
    idle, boxed = 0, False  # moves in a row chosen with nothing tracked; a box came
    for action, was_tracked, here in zip(actions, tracked, best, strict=True):
        boxed |= was_tracked
        assert (action == REQUEST) == (idle >= lap and (not boxed or here < confidence))
        idle = idle + 1 if action == RIGHT and not was_tracked else 0
    for bad in ({"moves": -1}, {"confidence": 1.5}):
        with pytest.raises(ValueError, match="lap"):
            LapGuard(**bad)


@pytest.mark.slow
def test_export_keeps_only_the_policy(tmp_path: Path) -> None:
    from agent.checkpoint import POLICY_KEYS, export_policy, load_checkpoint

    ckpt = train(tiny_config(episodes=2), tmp_path / "run", progress=False)
    out = export_policy(ckpt, tmp_path / "agent.pt")
    assert set(load_checkpoint(out)) == set(POLICY_KEYS)
    assert out.stat().st_size < 0.5 * Path(ckpt).stat().st_size
    policy = AgentPolicy.from_checkpoint(out)
    original = AgentPolicy.from_checkpoint(ckpt)
    for a, b in zip(policy.network.parameters(), original.network.parameters(), strict=True):
        assert torch.equal(a, b)
