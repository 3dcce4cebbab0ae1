"""One round of training episodes: ``n_envs`` environments each play one episode side by side.

The acting half of :mod:`agent.train`, kept apart so that the single-process trainer and the
Ray actors of :mod:`agent.distributed` play episodes with the same code. Each step the network
picks every environment's action in one batched forward pass (epsilon-greedy, or a guide's
action on guided episodes); each environment's transitions are staged, with the LSTM state the
network had before each step, and handed over whole when the round ends: the replay takes
episodes whole and in order.

``on_steps`` is called after each batched step with the number of environment steps it took:
the single-process trainer makes its gradient updates there, so that acting and learning
interleave exactly as they always have. ``stop`` is asked before each step.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from agent.agent_policy import observation_tensors
from agent.config import TrainConfig
from agent.dqn import QNetwork, allowed_actions, masked
from agent.env import OrbitEnv
from agent.schedule import epsilon_at, guide_for, reset_arguments

Transition = tuple[dict[str, Any], int, float, bool, tuple[np.ndarray, np.ndarray] | None]
"""(observation, action, reward, terminated, LSTM state before the step) as the replay adds it."""


@dataclass
class Round:
    """What a round of episodes produced, in the order of ``ids``."""

    ids: list[int]
    """The training episode indices played."""
    transitions: list[list[Transition]]
    """Each episode's transitions, in step order."""
    finals: list[dict[str, Any]]
    """Each episode's final observation (a truncated episode bootstraps from it)."""
    guided: list[bool]
    """Whether a guide (a hand-written rule), not the agent, played the episode."""
    results: list[dict[str, Any]]
    """Each episode's outcome for the training log (return, P_T, asks, steps, ...)."""
    elapsed_s: float
    """Wall time the round took to play."""

    @property
    def steps(self) -> int:
        return sum(len(t) for t in self.transitions)


def network_for(config: TrainConfig) -> QNetwork:
    """A fresh Q-network reading the inputs ``config`` trains with (the learner's, and each
    actor's copy, which the learner's weights then fill)."""
    return QNetwork(
        config.lstm_hidden,
        time_input=config.time_input,
        coverage_input=config.coverage_input,
        trainee_input=config.trainee_input,
        asked_input=config.asked_input,
    )


def round_ids(config: TrainConfig, first: int) -> list[int]:
    """The episodes of the round that starts at episode ``first``: ``n_envs`` of them, fewer
    at the schedule's end."""
    return list(range(first, min(first + config.n_envs, config.episodes)))


def stored_states(
    lstm_state: tuple[torch.Tensor, torch.Tensor] | None, n: int, size: int
) -> list[tuple[np.ndarray, np.ndarray] | None]:
    """Each environment's (h, c) before this step, for the replay (None where it keeps none)."""
    if size == 0:
        return [None] * n
    if lstm_state is None:
        zeros = np.zeros(size, dtype=np.float32)
        return [(zeros, zeros)] * n
    h, c = (t[0].numpy().copy() for t in lstm_state)
    return [(h[j], c[j]) for j in range(n)]


def play_round(
    q_net: QNetwork,
    envs: list[OrbitEnv],
    config: TrainConfig,
    ids: list[int],
    rng: np.random.Generator,
    fixed_space: Any = None,
    on_steps: Callable[[int], None] | None = None,
    stop: Callable[[], bool] | None = None,
) -> Round:
    """Play episodes ``ids`` (at most ``len(envs)``) to their ends; ``rng`` draws the
    exploration. Raises KeyboardInterrupt where ``stop()`` turns true mid-round."""
    start = time.perf_counter()
    state_size = config.lstm_hidden if config.stored_state else 0
    obs: list[dict[str, Any]] = []
    guides = [guide_for(config, e) for e in ids]
    for j, e in enumerate(ids):
        reset_seed, options = reset_arguments(config, e, fixed_space)
        o, _info = envs[j].reset(seed=reset_seed, options=options)
        obs.append(o)
    transitions: list[list[Transition]] = [[] for _ in ids]
    finals: list[dict[str, Any] | None] = [None] * len(ids)
    results: list[dict[str, Any] | None] = [None] * len(ids)
    returns, lstm_state = [0.0] * len(ids), None
    while any(r is None for r in results):
        if stop is not None and stop():
            raise KeyboardInterrupt
        images, positions, scalars = observation_tensors(obs)
        before = stored_states(lstm_state, len(ids), state_size)
        with torch.no_grad():
            q, lstm_state = q_net(images, positions, lstm_state, **scalars)
        allowed = allowed_actions(images[:, 0])
        greedy = masked(q[:, 0], allowed).argmax(dim=1).tolist()
        taken = 0
        for j, e in enumerate(ids):
            if results[j] is not None:
                continue  # this episode is over: it waits for the round's end
            if guides[j] is not None:
                action = guides[j].act(obs[j])
            elif rng.random() < epsilon_at(config, e):
                choices = torch.nonzero(allowed[j]).flatten().tolist()
                action = choices[int(rng.integers(len(choices)))]
            else:
                action = greedy[j]
            next_obs, r, terminated, truncated, info = envs[j].step(action)
            transitions[j].append((obs[j], action, r, terminated, before[j]))
            obs[j], returns[j] = next_obs, returns[j] + r
            taken += 1
            if terminated or truncated:
                finals[j] = next_obs
                results[j] = {
                    "return": returns[j],
                    "P_T": info["P"],
                    "P_0": envs[j].P[0],
                    "sum_u": info["sum_u"],
                    "steps": info["steps"],
                    "timed": info["time"],
                    "truncated": int(truncated),
                    "scene_seed": info["scene_seed"],
                }
        if on_steps is not None:
            on_steps(taken)
    return Round(
        ids=list(ids),
        transitions=transitions,
        finals=[f for f in finals if f is not None],
        guided=[g is not None for g in guides],
        results=[r for r in results if r is not None],
        elapsed_s=time.perf_counter() - start,
    )


__all__ = ["Round", "Transition", "network_for", "play_round", "round_ids", "stored_states"]
