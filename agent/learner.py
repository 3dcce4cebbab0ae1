"""The learning half of training: the network, its target, the optimiser and the replay.

One :class:`Learner` owns everything a checkpoint holds. Whoever plays the episodes (the
single-process loop of :mod:`agent.train`, or Ray actors in :mod:`agent.distributed`) hands
it environment steps (:meth:`Learner.on_steps`, which makes the gradient updates they have
earned) and finished rounds (:meth:`Learner.finish_round`: into the replay, the logs, the
periodic evaluation, snapshots and checkpoints). The replay changes only there, between
rounds, which is what keeps every checkpoint consistent with its replay file.
"""

from __future__ import annotations

import copy
import logging
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from agent.allocator import keep_freed_memory
from agent.checkpoint import (
    TRAINING_KEYS,
    CheckpointError,
    load_checkpoint,
    network_from_checkpoint,
    restore_rng,
    save_checkpoint,
)
from agent.config import TrainConfig
from agent.dqn import QNetwork, td_loss
from agent.replay import SequenceReplay
from agent.rounds import Round, network_for
from agent.schedule import crossed, epsilon_at, n_obs_at
from agent.train_log import TrainLog
from agent.training_support import (
    Evaluator,
    checkpoint_state,
    load_training_state,
    previous_replay,
    to_tensors,
)
from agent.weight_average import WeightAverages

log = logging.getLogger(__name__)

# Fields that may change on resume: they do not change what is learned.
RESUMABLE_CHANGES = frozenset(
    {
        "episodes",
        "eval_every",
        "eval_episodes",
        "checkpoint_every",
        "rerun",
        "averages",
        "snapshot_every",
    }
)


def widened(start: QNetwork, net: QNetwork) -> dict[str, torch.Tensor]:
    """``start``'s weights for ``net``, which may read inputs ``start`` does not (the coverage,
    the trainee's two, the asked distance): its LSTM weights on them start at zero, so ``net``
    acts exactly as ``start``."""
    weights = start.state_dict()
    missing = net.input_width() - start.input_width()
    if missing <= 0:
        return weights
    key = "lstm.weight_ih_l0"
    w = weights[key]
    weights[key] = torch.cat([w, torch.zeros(w.shape[0], missing, dtype=w.dtype)], dim=1)
    return weights


def _initialise_from(path: Path, config: TrainConfig, q_net: QNetwork) -> None:
    """Start ``q_net`` from a first stage's network, refusing one that does not fit."""
    start = network_from_checkpoint(load_checkpoint(path), path)
    for name in ("lstm_hidden", "time_input"):
        if getattr(start, name) != getattr(config, name):
            raise CheckpointError(
                f"{path}: its network has {name} {getattr(start, name)}, "
                f"this run {getattr(config, name)}"
            )
    if start.coverage_input and not config.coverage_input:
        raise CheckpointError(f"{path}: its network reads the coverage, this run's not")
    if start.trainee_input and not config.trainee_input:
        raise CheckpointError(f"{path}: its network reads the trainee input, this run's not")
    if start.asked_input and not config.asked_input:
        raise CheckpointError(f"{path}: its network reads the asked input, this run's not")
    q_net.load_state_dict(widened(start, q_net))


class Learner:
    """The network, target, optimiser, replay, counters and logs of one run in ``out_dir``."""

    def __init__(self, config: TrainConfig, out_dir: Path, resume: bool = False) -> None:
        self.config = config
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.ckpt_path = self.out_dir / "checkpoint.pt"
        self.replay_path = self.out_dir / "replay.npz"
        if self.ckpt_path.exists() and not resume:
            raise FileExistsError(
                f"{self.ckpt_path} exists: resume it or choose another output directory"
            )
        keep_freed_memory()  # an update then reuses its buffers instead of faulting them in
        torch.manual_seed(config.seed)
        self.rng = np.random.default_rng(config.seed)
        self.q_net = network_for(config)
        self.target = copy.deepcopy(self.q_net)
        self.optimizer = torch.optim.Adam(self.q_net.parameters(), lr=config.lr)
        state_size = config.lstm_hidden if config.stored_state else 0
        self.replay = SequenceReplay(config.replay_steps, config.seq_len, state_size=state_size)
        self.counters = {"episode": 0, "env_steps": 0, "updates": 0, "credit": 0}
        recording_id = str(np.random.default_rng([config.seed, 2**20]).bytes(16).hex())
        state: dict[str, Any] = {}
        if resume:
            state = load_checkpoint(self.ckpt_path, require=TRAINING_KEYS)
            recording_id = load_training_state(
                state, self.ckpt_path, self.replay_path, config, RESUMABLE_CHANGES,
                self.q_net, self.target, self.optimizer, self.replay,
            )  # fmt: skip
            self.counters.update(state["counters"])
            restore_rng(state["rng"], self.rng)
            log.info("resumed %s at episode %d", self.ckpt_path, self.counters["episode"])
        elif config.init_from is not None:
            _initialise_from(Path(config.init_from), config, self.q_net)
            self.target.load_state_dict(self.q_net.state_dict())
            log.info("network initialised from %s", config.init_from)
        self.recording_id = recording_id
        self.averages = WeightAverages(self.q_net, config.averages)
        if resume:
            for key in self.averages.load(state.get("averaged"), self.q_net):
                log.info("average %s starts at the resumed network", key)
        self.train_log = TrainLog(
            self.out_dir, recording_id, self.counters["episode"] if resume else None,
            rerun=config.rerun,
        )  # fmt: skip
        self.evaluator: Evaluator | None = None
        self.losses: list[float] = []
        """The losses of the updates since the last round was logged."""
        self._saved_token = state["replay_token"] if resume else None
        self._replay_dirty = False  # the replay is ahead of the snapshot (between the two)
        self.snapshot = self._state()
        if not resume:
            self.checkpoint()

    @property
    def episode(self) -> int:
        """Episodes finished (and in the replay)."""
        return self.counters["episode"]

    def _state(self) -> dict[str, Any]:
        return checkpoint_state(
            self.q_net, self.target, self.optimizer, self.counters, self.rng, self.config,
            self.recording_id, self.averages.state(),
        )  # fmt: skip

    def checkpoint(self) -> None:
        """Write the last consistent state (the end of the last finished round)."""
        snap = self.snapshot
        if self._replay_dirty:
            log.error("no checkpoint: the replay changed after the last consistent state")
            return
        previous = previous_replay(self.replay_path)
        if self._saved_token != snap["replay_token"]:  # the replay changes only between rounds
            # The replay the checkpoint on disk names stays until the new checkpoint is
            # written: a run killed between the two files resumes from the old pair.
            if self.replay_path.exists():
                os.replace(self.replay_path, previous)
            self.replay.save(self.replay_path, {"token": np.array(snap["replay_token"])})
            self._saved_token = snap["replay_token"]
        save_checkpoint(snap, self.ckpt_path)
        previous.unlink(missing_ok=True)
        log.debug("checkpoint at episode %d", snap["counters"]["episode"])

    def update(self) -> float:
        """One gradient step on a batch of sequences from the replay; returns its loss."""
        config = self.config
        batch = to_tensors(self.replay.sample(config.batch, self.rng))
        loss = td_loss(
            self.q_net, self.target, batch, config.gamma, config.demo_weight, config.demo_margin
        )
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.q_net.parameters(), config.max_grad_norm)
        self.optimizer.step()
        self.averages.update(self.q_net)
        self.counters["updates"] += 1
        if self.counters["updates"] % config.target_update_every == 0:
            self.target.load_state_dict(self.q_net.state_dict())
        return float(loss.detach())

    def on_steps(self, n: int) -> None:
        """``n`` environment steps were taken: make the updates they earn (one per
        ``train_every`` steps, none before the replay holds ``learning_starts``)."""
        counters = self.counters
        counters["env_steps"] += n
        counters["credit"] += n
        if self.replay.transitions < self.config.learning_starts:
            counters["credit"] = 0  # no backlog of updates before learning starts
        while counters["credit"] >= self.config.train_every:
            counters["credit"] -= self.config.train_every
            self.losses.append(self.update())

    def finish_round(self, played: Round, steps_per_s: float | None = None) -> None:
        """A round's episodes into the replay and the logs; evaluation, snapshot and
        checkpoint where their schedules fall. ``steps_per_s``: the acting rate to log
        (default: the round's own)."""
        config, counters = self.config, self.counters
        self._replay_dirty = True
        for e, transitions, final, demo in zip(
            played.ids, played.transitions, played.finals, played.guided, strict=True
        ):
            for o, a, r, d, h_c in transitions:
                self.replay.add(o, a, r, d, e, demo=demo, state=h_c)
            self.replay.add_final(final, episode_id=e)
        first = counters["episode"]
        counters["episode"] += len(played.ids)
        rate = steps_per_s if steps_per_s is not None else played.steps / played.elapsed_s
        loss = float(np.mean(self.losses)) if self.losses else float("nan")
        for e, result, demo in zip(played.ids, played.results, played.guided, strict=True):
            lo, hi = n_obs_at(config, e)
            self.train_log.episode(
                {
                    **result,
                    "episode": e,
                    "epsilon": epsilon_at(config, e),
                    "guided": int(demo),
                    "loss": loss,
                    "n_obs_lo": lo,
                    "n_obs_hi": hi,
                    "updates": counters["updates"],
                    "env_steps": counters["env_steps"],
                    "steps_per_s": rate,
                }
            )
        self.losses = []
        done = counters["episode"]
        if crossed(config.eval_every, first, done):
            self.evaluator = self.evaluator or Evaluator(config)
            self.train_log.evaluation({"episode": done, **self.evaluator(self.q_net)})
        self.snapshot = self._state()
        self._replay_dirty = False
        if crossed(config.snapshot_every, first, done):
            self.averages.snapshot(self.q_net, self.out_dir / "snapshots", done)
        if crossed(config.checkpoint_every, first, done):
            self.checkpoint()

    def progress_bar(self, desc: str, enabled: bool) -> tqdm:
        """A progress bar over the run's episodes, starting where the run stands."""
        return tqdm(
            total=self.config.episodes, initial=self.episode, unit="episode", desc=desc,
            disable=not enabled,
        )  # fmt: skip

    def interrupted(self) -> None:
        """Say where a stopped run stands: what the checkpoint holds, and what resume redoes."""
        log.warning(
            "interrupted: the checkpoint holds episode %d; resume to redo the rest",
            self.snapshot["counters"]["episode"],
        )

    def close(self) -> Path:
        """The final checkpoint (of the last finished round) and the logs closed."""
        self.checkpoint()
        self.train_log.close()
        log.info(
            "trained %d episodes; checkpoint %s",
            self.snapshot["counters"]["episode"], self.ckpt_path,
        )  # fmt: skip
        return self.ckpt_path


__all__ = ["RESUMABLE_CHANGES", "Learner", "widened"]
