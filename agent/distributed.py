"""``curiosity train --ray``: acting on Ray actors, learning in one learner (Ape-X / R2D2 shape).

Read :func:`train_distributed` top to bottom. The learner (this process) owns the network,
the replay and the optimiser (:class:`agent.learner.Learner`, the same as the single-process
trainer's). ``actors`` Ray actors (:class:`RoundActor`) each hold ``n_envs`` environments
with their own trainees and a copy of the network; each call plays one round of episodes
and returns them whole, with the LSTM state stored at every step. The learner hands out
rounds in episode order, ``jobs_per_actor`` queued at each actor so that none waits for it,
takes them back in the same order, makes the updates their steps earn while the actors play
on, and broadcasts its weights every ``weights_every`` updates (one object in Ray's store,
fetched once by each actor).

What each episode is (scene, seeds, budget, epsilon, guide) follows from the run seed and its
index (:mod:`agent.schedule`), and an actor's exploration from the seed and its round, so a
round's result depends only on the weights it was given. Taking rounds back in order then
makes a run repeatable for a given seed and number of actors; it differs from the
single-process run, whose actor is always up to date. A killed actor is restarted by Ray,
which runs its queued rounds again with the same arguments: the run goes on, with the same
numbers. A killed learner resumes from its last checkpoint (``--resume``), like any run.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import pickle
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import ray
import torch

from agent.checkpoint import weights_copy
from agent.cluster import connected
from agent.config import ClusterConfig, TrainConfig
from agent.env import OrbitEnv
from agent.learner import Learner
from agent.rounds import Round, network_for, play_round, round_ids
from agent.training_support import StopRequest, deterministic
from orbit.durable import write_json_atomic

log = logging.getLogger(__name__)

EXPLORATION_STREAM = 4
"""The stream of an actor's exploration generator (rng [seed, first episode, 4])."""


class RoundActor:
    """A Ray actor: ``n_envs`` environments and a copy of the network, playing rounds."""

    def __init__(self, config: TrainConfig) -> None:
        from agent.train import fixed_training_space

        torch.use_deterministic_algorithms(True)
        torch.set_num_threads(1)  # the actors are the parallelism
        self.config = config
        self.q_net = network_for(config)
        self.envs = [OrbitEnv(config.env_config()) for _ in range(config.n_envs)]
        self.fixed_space = fixed_training_space(config, self.envs[0])
        self.version = -1

    def play(self, version: int, weights: list[Any], ids: list[int]) -> Round:
        """Play episodes ``ids`` with weights ``version`` (``weights`` holds their ObjectRef,
        fetched only when the version is new)."""
        if version != self.version:
            self.q_net.load_state_dict(ray.get(weights[0]))
            self.version = version
        rng = np.random.default_rng([self.config.seed, ids[0], EXPLORATION_STREAM])
        return play_round(self.q_net, self.envs, self.config, ids, rng, self.fixed_space)


class ThroughputStats:
    """Where the learner's time goes, for ``throughput.json``: acting rate, updates per
    second, the learner's busy share, and the bytes a round of episodes costs on the wire.
    The clock starts at the first round back (the actors' start-up is not acting)."""

    def __init__(self, counters: dict[str, int]) -> None:
        self.counters = counters
        self.start: float | None = None
        self.steps0 = self.updates0 = 0
        self.wait_s = self.learn_s = 0.0
        self.rounds = self.episodes = 0
        self.round_bytes: int | None = None
        self.round_steps = 0

    @contextlib.contextmanager
    def waiting(self) -> Iterator[None]:
        t = time.perf_counter()
        yield
        if self.start is not None:
            self.wait_s += time.perf_counter() - t

    @contextlib.contextmanager
    def learning(self, played: Round) -> Iterator[None]:
        t = time.perf_counter()
        if self.round_bytes is None:  # once: pickling a round costs as much as sending it
            self.round_bytes, self.round_steps = len(pickle.dumps(played)), played.steps
        first = self.start is None
        yield
        if first:  # the first round sets the clock
            self.start = time.perf_counter()
            self.steps0, self.updates0 = self.counters["env_steps"], self.counters["updates"]
            return
        self.learn_s += time.perf_counter() - t
        self.rounds += 1
        self.episodes += len(played.ids)

    def elapsed(self) -> float:
        return 0.0 if self.start is None else time.perf_counter() - self.start

    def steps_per_s(self) -> float:
        elapsed = self.elapsed()
        return (self.counters["env_steps"] - self.steps0) / elapsed if elapsed > 0 else 0.0

    def write(self, path: Path, cluster: ClusterConfig) -> None:
        elapsed = self.elapsed()
        updates = self.counters["updates"] - self.updates0
        summary = {
            "actors": cluster.actors,
            "rounds_timed": self.rounds,
            "episodes_timed": self.episodes,
            "elapsed_s": elapsed,
            "env_steps_per_s": self.steps_per_s(),
            "updates_per_s": updates / elapsed if elapsed > 0 else 0.0,
            "learner_busy_share": self.learn_s / elapsed if elapsed > 0 else 0.0,
            "learner_wait_share": self.wait_s / elapsed if elapsed > 0 else 0.0,
            "bytes_per_step": self.round_bytes / self.round_steps if self.round_steps else None,
        }
        write_json_atomic(path, summary, indent=2)
        log.info("throughput: %s", summary)


def train_distributed(
    config: TrainConfig,
    cluster: ClusterConfig,
    out_dir: Path,
    resume: bool = False,
    progress: bool = True,
    stop_after: int | None = None,
) -> Path:
    """:func:`agent.train.train` with the episodes played on Ray actors; returns the
    checkpoint. The learner's own torch work runs on ``config.threads`` threads."""
    with deterministic(config.threads), StopRequest() as stop, connected(cluster):
        # -- setup ---------------------------------------------------------------------------
        learner = Learner(config, out_dir, resume)
        remote = ray.remote(
            num_cpus=cluster.cpus_per_actor, max_restarts=-1, max_task_retries=-1
        )(RoundActor)  # fmt: skip
        actors = [remote.remote(config) for _ in range(cluster.actors)]
        last = min(config.episodes, stop_after or config.episodes)
        version, weights = 0, [ray.put(weights_copy(learner.q_net))]
        broadcast_at = learner.counters["updates"]
        pending: collections.deque[tuple[Any, int]] = collections.deque()
        next_episode = learner.episode
        bar = learner.progress_bar(f"train ({cluster.actors} actors)", progress)

        def dispatch(actor: int) -> None:
            """The next round, to ``actor``, with the latest weights."""
            nonlocal next_episode
            if next_episode >= last:
                return
            ids = round_ids(config, next_episode)
            pending.append((actors[actor].play.remote(version, weights, ids), actor))
            next_episode = ids[-1] + 1

        for _ in range(cluster.jobs_per_actor):
            for actor in range(len(actors)):
                dispatch(actor)
        stats = ThroughputStats(learner.counters)
        try:
            while pending and not stop.requested:
                # -- the oldest round back; its actor gets the next one at once ---------------
                ref, actor = pending.popleft()
                with stats.waiting():
                    played: Round = ray.get(ref)
                dispatch(actor)
                # -- the updates its steps earn, while the actors play on ---------------------
                with stats.learning(played):
                    learner.on_steps(played.steps)
                    if learner.counters["updates"] - broadcast_at >= cluster.weights_every:
                        version += 1
                        weights = [ray.put(weights_copy(learner.q_net))]
                        broadcast_at = learner.counters["updates"]
                    learner.finish_round(played, steps_per_s=stats.steps_per_s())
                bar.update(len(played.ids))
                bar.set_postfix(sps=f"{stats.steps_per_s():.1f}", weights=version)
        except KeyboardInterrupt:
            learner.interrupted()
        finally:
            path = learner.close()
            bar.close()
            for ref, _ in pending:  # rounds never taken back: not to be retried
                ray.cancel(ref)
            for a in actors:
                ray.kill(a)
            stats.write(learner.out_dir / "throughput.json", cluster)
    return path


__all__ = ["RoundActor", "train_distributed"]
