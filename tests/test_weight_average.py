"""Weight averages of the Q-network: the arithmetic, that they learn nothing, snapshots, export."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from agent.checkpoint import CheckpointError, export_policy, load_checkpoint
from agent.dqn import QNetwork
from agent.train import train
from agent.weight_average import WeightAverages
from curiosity_cli import main
from tests.support.tiny_training import tiny_config


def filled(value: float) -> QNetwork:
    net = QNetwork(lstm_hidden=8)
    with torch.no_grad():
        for p in net.parameters():
            p.fill_(value)
    return net


def test_each_update_moves_the_average_a_share_of_the_way() -> None:
    averages = WeightAverages(filled(0.0), (0.5, 0.9))
    for value in (1.0, 3.0):
        averages.update(filled(value))
    # avg = d (d 0 + (1 - d) 1) + (1 - d) 3
    for key, expected in (("0.5", 0.5 * 0.5 + 0.5 * 3), ("0.9", 0.9 * 0.1 + 0.1 * 3)):
        for p in averages.networks[key].parameters():
            assert torch.allclose(p, torch.full_like(p, expected)), key
    fresh = averages.load({"0.5": averages.networks["0.5"].state_dict()}, filled(7.0))
    assert fresh == ["0.9"]  # a decay the stored state lacks starts at the given network
    assert all(torch.all(p == 7.0) for p in averages.networks["0.9"].parameters())


@pytest.mark.slow
def test_averages_change_nothing_learned_and_are_snapshot_and_exported(tmp_path: Path) -> None:
    plain = torch.load(train(tiny_config(averages=()), tmp_path / "plain", progress=False),
                       weights_only=True)  # fmt: skip
    assert plain["averaged"] == {}
    config = tiny_config(averages=(0.5,), snapshot_every=2)
    ckpt = train(config, tmp_path / "avg", progress=False)
    state = torch.load(ckpt, weights_only=True)
    assert state["counters"] == plain["counters"] and state["counters"]["updates"] > 1
    for key in ("network", "target"):
        assert all(torch.equal(v, state[key][k]) for k, v in plain[key].items()), key
    average = state["averaged"]["0.5"]
    assert any(not torch.equal(v, average[k]) for k, v in state["network"].items())

    snaps = sorted(p.name for p in (tmp_path / "avg" / "snapshots").iterdir())
    assert snaps == ["00002.pt", "00002_avg0.5.pt", "00004.pt", "00004_avg0.5.pt"]
    last = load_checkpoint(tmp_path / "avg" / "snapshots" / "00004_avg0.5.pt")
    assert all(torch.equal(v, last["network"][k]) for k, v in average.items())

    assert main(["export", "--checkpoint", str(ckpt), "--out", str(tmp_path / "a.pt"),
                 "--average", "0.5"]) == 0  # fmt: skip
    exported = load_checkpoint(tmp_path / "a.pt")["network"]
    assert all(torch.equal(v, exported[k]) for k, v in average.items())
    with pytest.raises(CheckpointError, match=r"no weight average 0.9 \(it keeps: 0.5\)"):
        export_policy(ckpt, tmp_path / "b.pt", average=0.9)


@pytest.mark.parametrize("averages", [(1.0,), (0.0,), (-0.5,)])
def test_bad_decays_are_refused(averages: tuple[float, ...]) -> None:
    with pytest.raises(ValueError, match="averages must be decays in"):
        tiny_config(averages=averages)
