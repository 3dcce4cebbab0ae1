"""The plumbing of :mod:`agent.train`, kept out of its loop: checkpoint state, resume checks,
determinism, Ctrl-C handling and the periodic evaluation."""

from __future__ import annotations

import contextlib
import copy
import logging
import signal
import threading
from collections.abc import Iterator
from dataclasses import asdict, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from agent.agent_policy import AgentPolicy
from agent.checkpoint import FORMAT, CheckpointError, rng_state, weights_copy
from agent.dqn import QNetwork
from agent.env import OrbitEnv, reward
from agent.idle import LapGuard
from agent.replay import SequenceReplay

if TYPE_CHECKING:
    from agent.config import TrainConfig

log = logging.getLogger(__name__)

ADDED_FIELDS: dict[str, Any] = {
    "stored_state": False,
    "time_input": False,
    "coverage_input": False,
    "trainee_input": False,
    "asked_input": False,
    "return_cost": 0.0,
    "part_check": False,
    "part_offset": 0.0,
    "count_stays": True,
    "budgets": (),
    "guides": (),
    "guide_fraction": 0.0,
    "decoys": (0, 0),
    "averages": (),
    "snapshot_every": 0,
    "props": (0, 0),
}
"""TrainConfig fields added (or whose default changed) after runs were made, with the value
those runs had: a stored configuration without one resumes with this value, not with
today's default."""


@contextlib.contextmanager
def deterministic(threads: int) -> Iterator[None]:
    """Deterministic torch kernels on ``threads`` threads for the duration (resume must
    reproduce a run bit for bit); the previous settings come back afterwards, so the rest of
    the process is unaffected."""
    previous = torch.are_deterministic_algorithms_enabled(), torch.get_num_threads()
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(previous[0])
        torch.set_num_threads(previous[1])


class StopRequest:
    """SIGINT handling while training: the first Ctrl-C asks the loop to stop at the next step
    (it then writes a consistent checkpoint), so no update or environment step is cut in half;
    a second one raises KeyboardInterrupt at once. Outside the main thread signals cannot be
    caught, and Ctrl-C raises KeyboardInterrupt as usual (training handles both)."""

    def __init__(self) -> None:
        self.requested = False
        self._previous: Any = None

    def _handle(self, signum: int, frame: Any) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        log.warning("Ctrl-C: stopping at the next step (press again to stop at once)")

    def __enter__(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)


def to_tensors(batch: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """A replay sample as tensors (sharing memory with the arrays)."""
    return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in batch.items()}


def replay_token(counters: dict[str, int]) -> str:
    """Names the replay content a checkpoint goes with (it changes only between rounds)."""
    return f"episode-{counters['episode']}-steps-{counters['env_steps']}"


def checkpoint_state(
    q_net: QNetwork,
    target: QNetwork,
    optimizer: torch.optim.Optimizer,
    counters: dict[str, int],
    rng: np.random.Generator,
    config: TrainConfig,
    recording_id: str,
    averaged: dict[str, dict[str, torch.Tensor]] | None = None,
) -> dict[str, Any]:
    """A copy of everything training needs to continue from here (see agent.checkpoint);
    ``averaged``: the weight averages' state dicts by decay (``agent.weight_average``)."""
    return {
        "format": FORMAT,
        "lstm_hidden": q_net.lstm_hidden,
        "network": weights_copy(q_net),
        "target": weights_copy(target),
        "optimizer": copy.deepcopy(optimizer.state_dict()),
        "counters": dict(counters),
        "rng": rng_state(rng),
        "config": asdict(config),
        "replay_token": replay_token(counters),
        "recording_id": recording_id,
        "averaged": averaged or {},
    }


def _plain(value: Any) -> Any:
    """Tuples as lists, recursively: a config compared after a round trip through a file."""
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


def load_training_state(
    state: dict[str, Any],
    ckpt_path: Path,
    replay_path: Path,
    config: TrainConfig,
    resumable: frozenset[str],
    q_net: QNetwork,
    target: QNetwork,
    optimizer: torch.optim.Optimizer,
    replay: SequenceReplay,
) -> str:
    """Restore a checkpoint and its replay into the given objects; returns the recording id.

    Refuses (CheckpointError, naming the file) a config that differs in a field outside
    ``resumable``: the resumed run would not be the run that was stopped.
    """
    current = _plain(asdict(config))
    stored = _plain({**ADDED_FIELDS, **state["config"]})
    changed = sorted(k for k in current if stored.get(k) != current[k] and k not in resumable)
    if changed:
        detail = ", ".join(f"{k}: {stored.get(k)!r} -> {current[k]!r}" for k in changed)
        raise CheckpointError(f"{ckpt_path}: trained with a different configuration ({detail})")
    for k in sorted(k for k in current if stored.get(k) != current[k]):
        log.info("resume changes %s: %r -> %r", k, stored.get(k), current[k])
    try:
        q_net.load_state_dict(state["network"])
        target.load_state_dict(state["target"])
        optimizer.load_state_dict(state["optimizer"])
    except (RuntimeError, ValueError, KeyError) as exc:
        raise CheckpointError(f"{ckpt_path}: does not fit the agent ({exc})") from exc
    previous = previous_replay(replay_path)
    if previous.is_file() and _replay_token(previous) == state["replay_token"]:
        replay_path = previous  # killed after the replay was written, before its checkpoint
    if not replay_path.is_file():
        raise CheckpointError(f"{ckpt_path}: its replay {replay_path} is missing")
    try:
        arrays = replay.load(replay_path)
    except (ValueError, OSError, KeyError) as exc:
        raise CheckpointError(f"{replay_path}: not a usable replay file ({exc})") from exc
    token = str(arrays.get("token", ""))
    if token != state["replay_token"]:
        raise CheckpointError(
            f"{replay_path} (replay {token!r}) does not belong to {ckpt_path} "
            f"({state['replay_token']!r})"
        )
    return str(state.get("recording_id", ""))


def previous_replay(replay_path: Path) -> Path:
    """Where the replay of the checkpoint on disk waits while a newer one is written."""
    return replay_path.with_name(replay_path.stem + ".previous" + replay_path.suffix)


def _replay_token(path: Path) -> str | None:
    """The token stored in a replay file, read without loading its arrays (None: unreadable)."""
    try:
        with np.load(path) as arrays:
            return str(arrays["token"]) if "token" in arrays.files else None
    except (ValueError, OSError, KeyError):
        return None


def episode_return(p: list[float], u: list[int], env: OrbitEnv) -> float:
    """An episode's return from its AP curve and asks (untimed steps earn exactly 0)."""
    return float(sum(reward(env.config, p[i + 1] - p[i], bool(u[i])) for i in range(len(u))))


class Evaluator:
    """Greedy episodes of the agent on the held-out scenes, as ``curiosity evaluate --seed
    config.eval_seed`` runs them (same plan, same scenes, same start views)."""

    def __init__(self, config: TrainConfig) -> None:
        from agent.config import EvalConfig
        from agent.evaluate import plan_episodes

        self.eval_config = EvalConfig(
            strategies=("agent",),
            episodes=config.eval_episodes,
            seed=config.eval_seed,
            budget=config.budget,
            n_obs=config.eval_n_obs,
            style=config.style,
            texture_dir=config.texture_dir,
            props=config.props,
            detector=config.detector,
        )
        env_config = replace(self.eval_config.env_config(), w_p=config.w_p)
        self.env = OrbitEnv(env_config)
        self.plan = plan_episodes(self.eval_config, env_config.orbit.n_views)

    def __call__(self, network: QNetwork) -> dict[str, Any]:
        from agent.evaluate import run_episode, summarize

        episodes = [
            # The network alone (no lap guard): what training learnt, as it learnt it.
            run_episode("agent", self.env, AgentPolicy(network, guard=LapGuard(moves=0)), item)
            for item in self.plan
        ]
        summary = summarize(episodes, self.eval_config.budget)
        returns = [episode_return(ep["P"], ep["u"], self.env) for ep in episodes]
        return {
            "return": float(np.mean(returns)),
            "P_T": summary["P_T"],
            "P_1": summary["P_1"],
            "sum_u": summary["sum_u"],
            "itb": summary["itb"],
            "truncated": summary["truncated"],
        }


__all__ = [
    "ADDED_FIELDS",
    "Evaluator",
    "StopRequest",
    "checkpoint_state",
    "deterministic",
    "load_training_state",
    "previous_replay",
    "to_tensors",
]
