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

The policy also asks once it has moved a full lap in a row with nothing tracked before any box
came (``lap_moves``, 30 by default): the lap guard. Until a box comes no step trains, and after
a lap the drone has seen every view it will see, so without an ask the episode ends where it
began (P_T = P_0). The network trained with an ask penalty of 0.3 (run X2) did that in one
test episode of 60. Once a box has come the guard stays out of the way: asking again after
every idle lap raised P where one box had not been enough, but it doubled the asks on the
test sets, and an ask at a partly hidden view can hand the tracker a box too small for the
next views (one such episode fell from P 0.99 to 0.03 in two rounds). The numbers are in
``docs/experiments/2026-12-24-lap-guard.md``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from agent.checkpoint import load_checkpoint, network_from_checkpoint
from agent.dqn import SCALAR_INPUTS, LSTMState, QNetwork, allowed_actions
from agent.idle import LAP_MOVES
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
        lap_moves: int = LAP_MOVES,
    ) -> None:
        """``repeat_asks``: let the network ask again at a view without moving (the module
        docstring says why not), as in training. ``lap_moves``: moves in a row with nothing
        tracked, before any box, after which the policy asks at the next view it may ask at
        (0: never, the network alone, as in training)."""
        if not 0.0 <= epsilon <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {epsilon}")
        if lap_moves < 0:
            raise ValueError(f"lap_moves must be >= 0, got {lap_moves}")
        self.network = network.eval()
        self.epsilon = epsilon
        self.repeat_asks = repeat_asks
        self.lap_moves = lap_moves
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
        guard = self.lap_moves and not self._boxed and self._idle_moves >= self.lap_moves
        if guard and allowed[REQUEST]:
            action = REQUEST
        moving = action in (LEFT, RIGHT)
        self._idle_moves = self._idle_moves + 1 if moving and not allowed[STAY] else 0
        if action == REQUEST:
            self._asked_here = True
        elif moving:
            self._asked_here = False
        return action


__all__ = ["AgentPolicy", "observation_tensors"]
