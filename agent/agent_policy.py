"""The learned curiosity agent behind the :class:`agent.policies.Policy` protocol.

The Q-network is recurrent, so the policy keeps the LSTM state from step to step of an episode
and clears it in :meth:`AgentPolicy.reset`: the zero state is also where every training
sequence that starts at an episode's beginning starts, so acting and learning agree.

Besides the mask on stays with nothing tracked (``agent.dqn.allowed_actions``), the policy
never asks twice at a view without moving in between. The operator's answer for a view cannot
change while the drone stays on it: after a box the tracker already holds that box (a stay
trains on it for free), and after "not visible" the answer would be "not visible" again. The
network has no such mask in training, and its greedy action sometimes repeated the ask, up to
14 times in a row at an obstructed view. The check needs the policy's own last actions, which
the state image does not show, so it lives here and not in the network's mask.

The policy also asks when it has moved a full lap in a row with nothing tracked before any box
came (the lap guard, ``agent.idle.LapGuard``). Until a box comes no step trains, and after a
lap the drone has seen every view it will see, so without an ask the episode ends where it
began: run X2's network did that in one test episode of 60 (P_T = P_0). After a box the guard
can also ask after each idle lap at a view where the detector's best confidence is below
``LapGuard.confidence`` (off by default): one box is sometimes not enough and the network
circles to the end of the budget (the drone-scale ring at T = 240: P 0.73-0.85 with one box),
but on the validation sets those asks cost 29-36% of the ITB for 0.003-0.023 of P. The
numbers are in ``docs/experiments/2026-12-24-lap-guard.md``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from agent.checkpoint import load_checkpoint, network_from_checkpoint
from agent.dqn import SCALAR_INPUTS, LSTMState, QNetwork, allowed_actions
from agent.idle import LapGuard
from agent.steps import LEFT, REQUEST, RIGHT, STAY

Observation = dict[str, np.ndarray]


def observation_tensors(
    observations: list[Observation],
) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
    """Environment observations -> image (N, 1, 84, 84, 5) uint8, position (N, 1, 1) and the
    scalar inputs by the name :meth:`QNetwork.forward` takes them (time and, where the
    observations carry it, coverage; each (N, 1, 1))."""
    image = torch.from_numpy(np.stack([o["image"] for o in observations]))[:, None]

    def scalar(key: str) -> torch.Tensor:
        values = [np.asarray(o[key], dtype=np.float32).reshape(1) for o in observations]
        return torch.from_numpy(np.stack(values))[:, None]

    scalars = {k: scalar(k) for k in SCALAR_INPUTS if k in observations[0]}
    return image, scalar("position"), scalars


class AgentPolicy:
    """Greedy (or epsilon-greedy) actions of a trained Q-network, one episode at a time."""

    name = "agent"

    def __init__(
        self,
        network: QNetwork,
        epsilon: float = 0.0,
        repeat_asks: bool = False,
        guard: LapGuard | None = None,
    ) -> None:
        """``repeat_asks``: let the network ask again at a view without moving (the module
        docstring says why not), as in training. ``guard``: the lap guard (None: the default
        one; ``LapGuard(moves=0)``: the network alone, as in training)."""
        if not 0.0 <= epsilon <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {epsilon}")
        self.network = network.eval()
        self.epsilon = epsilon
        self.repeat_asks = repeat_asks
        self.guard = guard or LapGuard()
        self.reset()

    @classmethod
    def from_checkpoint(
        cls, path: str | Path, epsilon: float = 0.0, repeat_asks: bool = False
    ) -> AgentPolicy:
        """Load the network of a training checkpoint (weights_only; CheckpointError names a
        malformed file)."""
        state = load_checkpoint(Path(path))
        network = network_from_checkpoint(state, Path(path))
        return cls(network, epsilon=epsilon, repeat_asks=repeat_asks)

    def reset(self, seed: int | None = None) -> None:
        self._state: LSTMState | None = None
        self._rng = np.random.default_rng(seed)
        self._asked_here = False  # asked at this view since the last move
        self._idle_moves = 0  # moves in a row chosen with nothing tracked
        self._boxed = False  # a box has been tracked in this episode

    def q_values(self, observation: Observation) -> np.ndarray:
        """Q values of the four actions here, advancing the LSTM state by one step."""
        image, position, scalars = observation_tensors([observation])
        with torch.no_grad():
            q, self._state = self.network(image, position, self._state, **scalars)
        return q[0, 0].numpy()

    def act(self, observation: Observation) -> int:
        q = self.q_values(observation)  # always: the LSTM must see every step
        allowed = allowed_actions(torch.from_numpy(observation["image"])).numpy()
        self._boxed |= bool(allowed[STAY])  # a stay is allowed exactly where a box is tracked
        if self._asked_here and not self.repeat_asks:
            allowed[REQUEST] = False
        if self.epsilon and self._rng.random() < self.epsilon:
            action = int(self._rng.choice(np.flatnonzero(allowed)))
        else:
            action = int(np.where(allowed, q, -np.inf).argmax())
        if allowed[REQUEST] and self._guard_asks(observation):
            action = REQUEST
        moving = action in (LEFT, RIGHT)
        self._idle_moves = self._idle_moves + 1 if moving and not allowed[STAY] else 0
        if action == REQUEST:
            self._asked_here = True
        elif moving:
            self._asked_here = False
        return action

    def _guard_asks(self, observation: Observation) -> bool:
        """Whether the lap guard asks here (the module docstring says when and why)."""
        guard = self.guard
        if not guard.moves or self._idle_moves < guard.moves:
            return False
        best = observation["image"][..., 4].max()  # the best detection's confidence, x 255
        return not self._boxed or best < 255 * guard.confidence


__all__ = ["AgentPolicy", "observation_tensors"]
