"""Polyak-averaged copies of the Q-network, kept beside it during training (not in the paper).

Why: the greedy policy of one run swings from snapshot to snapshot (1.3 to 7 asks an episode
100 episodes apart, README), so which network gets shipped is a draw. An exponential moving
average of the weights (Polyak & Juditsky 1992; in deep RL e.g. Nikishin et al. 2018, "Improving
stability in deep RL with weight averaging") averages out the swings that come from the last
few hundred noisy updates. Averages never act during training and never enter the TD targets:
a run with them learns exactly what it would learn without, and they only add candidate
policies to snapshot, validate and export.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import torch

from agent.checkpoint import average_key, policy_state, save_checkpoint, weights_copy
from agent.dqn import QNetwork


class WeightAverages:
    """One averaged copy of ``network`` per decay: after each update, avg = d avg + (1 - d) w."""

    def __init__(self, network: QNetwork, decays: tuple[float, ...]) -> None:
        self.decays = decays
        self.networks = {average_key(d): copy.deepcopy(network).eval() for d in decays}

    @torch.no_grad()
    def update(self, network: QNetwork) -> None:
        for decay, averaged in zip(self.decays, self.networks.values(), strict=True):
            for avg, weight in zip(averaged.parameters(), network.parameters(), strict=True):
                avg.lerp_(weight, 1.0 - decay)

    def state(self) -> dict[str, dict[str, torch.Tensor]]:
        return {key: weights_copy(net) for key, net in self.networks.items()}

    def load(self, stored: dict[str, Any] | None, network: QNetwork) -> list[str]:
        """Restore the stored averages; a decay the checkpoint lacks (a run from before it was
        asked for) starts from ``network``. Returns the decays that started afresh."""
        fresh = []
        for key, net in self.networks.items():
            if stored and key in stored:
                net.load_state_dict(stored[key])
            else:
                net.load_state_dict(network.state_dict())
                fresh.append(key)
        return fresh

    def snapshot(self, network: QNetwork, directory: Path, episode: int) -> None:
        """Policy files (as ``curiosity export`` writes them) of the network and of each
        average: ``EPISODE.pt`` and ``EPISODE_avgDECAY.pt``, for validation after the run."""
        directory.mkdir(parents=True, exist_ok=True)
        named = {f"{episode:05d}": network}
        named.update({f"{episode:05d}_avg{k}": net for k, net in self.networks.items()})
        for name, net in named.items():
            save_checkpoint(policy_state(net), directory / f"{name}.pt")


__all__ = ["WeightAverages"]
