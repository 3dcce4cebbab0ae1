"""Training the curiosity agent (paper, Section 5.2): recurrent double dueling DQN, CleanRL style.

Read :func:`train` top to bottom: set up, then rounds of ``n_envs`` episodes. In a round every
environment plays one episode; each step the agent picks all their actions in one batched
forward pass, and every ``train_every`` environment steps it makes one gradient update on
sequences from replay. When the round's episodes are over they enter the replay, are logged,
and, on schedule, the agent is evaluated on held-out scenes and a checkpoint is written.

Why rounds: an environment mid-episode (its trainee, its KCF tracker) cannot be saved, so a
checkpoint is only taken where no episode is running. Finished environments wait for the
round's last one, which costs little: all environments step in this one process anyway. The
round's episodes enter the replay only at its end, so the replay is the same all round and a
run interrupted mid-round resumes from the round's start exactly (the state at that start is
kept in memory for this). Ctrl-C stops at the next step and writes that checkpoint; a second
Ctrl-C stops at once, and still writes it unless the replay was half updated.

Guided exploration (not in the paper): with ``guides`` a share of the episodes is played by a
hand-written rule instead of the agent, and with ``demo_weight`` DQfD's large-margin loss makes
the greedy action follow the rule's where TD learning does not argue otherwise. ``init_from``
starts a second stage from a first stage's network.

Seeds: training scene seeds lie in [1,000,000, 9,000,000), drawn per episode from the run seed
and the episode index, away from ``curiosity evaluate``'s scenes (session seed s uses
s * 1000 + i; session 0 is the test set) and from pretraining's (>= 10,000,000). The periodic
evaluation is ``curiosity evaluate --seed 900`` (scenes 900,000 + i): held out from training,
distinct from the test set.
"""

from __future__ import annotations

import copy
import logging
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from agent.agent_policy import observation_tensors
from agent.checkpoint import (
    TRAINING_KEYS,
    CheckpointError,
    load_checkpoint,
    network_from_checkpoint,
    restore_rng,
    save_checkpoint,
)
from agent.dqn import QNetwork, allowed_actions, masked, td_loss
from agent.env import EnvConfig, OrbitEnv
from agent.policies import make_policy
from agent.replay import SequenceReplay
from agent.schedule import crossed, epsilon_at, guide_for, n_obs_at, reset_arguments
from agent.train_log import TrainLog
from agent.training_support import (
    Evaluator,
    StopRequest,
    checkpoint_state,
    deterministic,
    load_training_state,
    to_tensors,
)
from agent.weight_average import WeightAverages
from sitl.world import SceneConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainConfig:
    """One training run; the defaults fit about three hours on two CPU cores."""

    episodes: int = 2000
    """Training episodes in all (the paper used more than 14,000 scenes)."""
    seed: int = 0
    """Run seed: network init, exploration, replay sampling and every episode's scene."""
    n_envs: int = 4
    """Environments stepped together in this process; their actions come from one forward."""
    gamma: float = 0.99
    lr: float = 1e-4
    """Adam learning rate."""
    batch: int = 16
    """Sequences per gradient update."""
    seq_len: int = 16
    """Steps per sequence; the first half only warms up the LSTM state (burn-in)."""
    lstm_hidden: int = 256
    stored_state: bool = True
    """Replay keeps the acting LSTM state of every step and each sampled sequence starts from
    it (R2D2, Kapturowski et al. 2019) instead of zeros. From zeros, nothing further back than
    a sequence's own 16 steps can inform a value (an ask answered "not visible", stays made),
    though the agent acts on whole episodes from one state. Runs from before this field had
    it off (``training_support.ADDED_FIELDS``)."""
    time_input: bool = True
    """The network also reads the share of the time budget spent (``agent.dqn``; not in the
    paper): with it the state is Markov for the finite budget, so "label a second view once
    the first has had enough rounds" needs no counting in the LSTM. Off: the paper's inputs.
    On by default since the shipped agent has it; runs from before this field had it off."""
    coverage_input: bool = False
    """The network also reads the label coverage (``agent.dqn``; not in the paper; needs
    ``time_input``): how far the nearest view trained with a box is, which decides whether a
    second label pays. With ``init_from`` a network without it starts with a zero weight on it,
    so the run begins from that network's policy exactly."""
    replay_steps: int = 30_000
    """Replay capacity in steps (35 KB each: about 1 GB)."""
    learning_starts: int = 2000
    """Transitions in replay before the first update."""
    train_every: int = 32
    """Environment steps (over all environments) per gradient update. With batch 16 x 16 this
    replays each step 8 times, as Atari DQN does (32 x 1 every 4 steps); an update costs about
    200 ms on 2 cores, so every 8 steps made training 3x slower (20 against 60 steps/s)."""
    target_update_every: int = 500
    """Gradient updates between copies of the online network into the target network."""
    max_grad_norm: float = 10.0
    """Gradients are clipped to this global norm (stability with a recurrent network)."""
    epsilon_start: float = 1.0
    epsilon_end: float = 0.1
    epsilon_fraction: float = 0.4
    """Epsilon falls linearly from start to end over this fraction of the episodes, then stays."""
    guides: tuple[str, ...] = ("ask2stay50gap10", "ask3stay30gap5")
    """Rule strategies (``make_policy`` names such as ``ask2stay20gap10``) that play a share of
    the training episodes in the agent's place; each guided episode draws one and plays it
    without exploration noise (a random ask is one the rule never makes up for). Q-learning is
    off-policy, so the learner values their sequences as well as its own: epsilon-greedy alone
    almost never strings together an ask and the twenty stays that make it pay."""
    guide_fraction: float = 0.25
    """Share of the training episodes played by a guide (0: the paper's exploration alone).
    The defaults, with ``time_input``, are the shipped agent's recipe."""
    demo_weight: float = 0.0
    """Weight of DQfD's large-margin loss on the guides' steps (Hester et al. 2018; 0: off, so
    their episodes are plain off-policy data); DQfD uses 1. At 1 with the ask-and-stay rules
    the agent learned only the rules' start, ask once and stay (README: guided training)."""
    demo_margin: float = 0.8
    """Margin by which the guide's action must lead the others' Q values (DQfD: 0.8)."""
    init_from: str | None = None
    """A checkpoint (or exported policy) whose network starts this run in place of a random
    initialisation: a second training stage. The replay and optimizer start empty."""
    curriculum: tuple[int, int] = (10, 20)
    """Obstacle level at the first and the last episode, linear in between (paper: 10 -> 20)."""
    curriculum_spread: int = 2
    """Episode e draws n_obs uniformly from [level(e) - spread, level(e)] (at least 0): scenes
    vary at each level, and the hardest scenes come only at the end."""
    decoys: tuple[int, int] = (0, 0)
    """Decoys (subject look-alikes) per training scene, drawn uniformly from this range per
    episode; 0-0: the paper's scenes. The hard test set has 2, which a run trained on none
    meets only there; two runs with 0-2 validated no better on it (README: decoys)."""
    budget: int = 100
    """Time budget T of each episode; the step cap is 4 T, as in evaluation."""
    w_p: float = 0.8
    """Weight of the learning reward against the asking penalty (paper: 0.8)."""
    detector: str = "fast"
    """Trainee detector (see EnvConfig)."""
    fixed_scene: int | None = None
    """Scene seed to train on in every episode, rendered once with ``curriculum[0]`` obstacles
    (tests, debugging); None: a fresh scene each episode."""
    eval_every: int = 100
    """Episodes between evaluations on held-out scenes (0: never)."""
    eval_episodes: int = 5
    eval_seed: int = 900
    """Evaluation session seed, as ``curiosity evaluate --seed``: scenes 1000 s + i."""
    eval_n_obs: tuple[int, int] = (10, 15)
    """Obstacles of the evaluation scenes (the paper's evaluation distribution)."""
    averages: tuple[float, ...] = (0.998,)
    """Decays of Polyak-averaged copies of the network kept beside it (``agent.weight_average``;
    not in the paper); 0.998 averages over about the last 500 updates (150 episodes). They
    never act or enter the targets, so they change nothing that is learned; they are snapshot
    and can be exported (``curiosity export --average D``). Their snapshots validated more
    evenly than the network's own (README: weight averaging). Empty: none."""
    snapshot_every: int = 0
    """Episodes between policy snapshots of the network and of each average, written to
    ``DIR/snapshots/`` for validation after the run (0: none)."""
    checkpoint_every: int = 50
    """Episodes between checkpoints (one is always written at the end, and on Ctrl-C); each
    rewrites the replay file too (about 1 GB when full)."""
    threads: int = 2
    """torch threads (the trainee and the agent share them)."""
    rerun: bool = True
    """Also log to a Rerun recording (train.rrd)."""

    def __post_init__(self) -> None:
        for name in (
            "episodes",
            "n_envs",
            "batch",
            "train_every",
            "target_update_every",
            "checkpoint_every",
            "threads",
            "eval_episodes",
            "budget",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.seq_len < 2 or self.replay_steps < 4 * self.seq_len:
            raise ValueError("need seq_len >= 2 and replay_steps >= 4 seq_len")
        if not 0.0 <= self.epsilon_end <= self.epsilon_start <= 1.0:
            raise ValueError("need 0 <= epsilon_end <= epsilon_start <= 1")
        if not 0.0 < self.epsilon_fraction <= 1.0 or not 0.0 <= self.gamma <= 1.0:
            raise ValueError("need 0 < epsilon_fraction <= 1 and 0 <= gamma <= 1")
        if min(self.curriculum) < 0 or self.curriculum_spread < 0 or self.eval_every < 0:
            raise ValueError("curriculum, curriculum_spread and eval_every must be >= 0")
        if self.coverage_input and not self.time_input:
            raise ValueError("coverage_input needs time_input")
        if self.decoys[0] > self.decoys[1]:
            raise ValueError(f"decoys must be a range A-B with A <= B, got {self.decoys}")
        for n in self.decoys:  # the scene's own bounds, checked now rather than mid-run
            SceneConfig(decoys=n)
        if any(not 0.0 < d < 1.0 for d in self.averages):
            raise ValueError(f"averages must be decays in (0, 1), got {self.averages}")
        if self.snapshot_every < 0:
            raise ValueError(f"snapshot_every must be >= 0, got {self.snapshot_every}")
        if not 0.0 <= self.guide_fraction <= 1.0:
            raise ValueError(f"guide_fraction must be in [0, 1], got {self.guide_fraction}")
        if self.demo_weight < 0.0 or self.demo_margin < 0.0:
            raise ValueError("demo_weight and demo_margin must be >= 0")
        if self.guide_fraction > 0 and not self.guides:
            raise ValueError("guides must name at least one strategy when guide_fraction > 0")
        for name in self.guides:
            if name in ("agent", "oracle"):
                raise ValueError(f"guides must be rule strategies, got {name!r}")
            make_policy(name)  # ValueError names an unknown strategy
        object.__setattr__(self, "guides", tuple(str(v) for v in self.guides))
        object.__setattr__(self, "averages", tuple(float(v) for v in self.averages))
        object.__setattr__(self, "curriculum", tuple(int(v) for v in self.curriculum))
        object.__setattr__(self, "decoys", tuple(int(v) for v in self.decoys))
        object.__setattr__(self, "eval_n_obs", tuple(int(v) for v in self.eval_n_obs))

    def env_config(self) -> EnvConfig:
        return EnvConfig(
            budget=self.budget, max_steps=4 * self.budget, w_p=self.w_p, detector=self.detector
        )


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
    """``start``'s weights for ``net``, which may read the coverage input where ``start`` does
    not: its LSTM weight on that input starts at zero, so ``net`` acts exactly as ``start``."""
    weights = start.state_dict()
    if start.coverage_input or not net.coverage_input:
        return weights
    key = "lstm.weight_ih_l0"
    w = weights[key]
    weights[key] = torch.cat([w, torch.zeros(w.shape[0], 1, dtype=w.dtype)], dim=1)
    return weights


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


def train(
    config: TrainConfig,
    out_dir: Path,
    resume: bool = False,
    progress: bool = True,
    stop_after: int | None = None,
) -> Path:
    """Train (or, with ``resume``, continue training) into ``out_dir``; returns the checkpoint.

    ``stop_after``: stop (with a checkpoint) once this many episodes are done in all, as if
    interrupted there: what a resume test and a time-boxed session need.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path, replay_path = out_dir / "checkpoint.pt", out_dir / "replay.npz"
    if ckpt_path.exists() and not resume:
        raise FileExistsError(f"{ckpt_path} exists: resume it or choose another output directory")
    with deterministic(config.threads), StopRequest() as stop:
        # -- setup ---------------------------------------------------------------------------
        torch.manual_seed(config.seed)
        rng = np.random.default_rng(config.seed)
        q_net = QNetwork(
            config.lstm_hidden,
            time_input=config.time_input,
            coverage_input=config.coverage_input,
        )
        target = copy.deepcopy(q_net)
        optimizer = torch.optim.Adam(q_net.parameters(), lr=config.lr)
        state_size = config.lstm_hidden if config.stored_state else 0
        replay = SequenceReplay(config.replay_steps, config.seq_len, state_size=state_size)
        counters = {"episode": 0, "env_steps": 0, "updates": 0, "credit": 0}
        recording_id = str(np.random.default_rng([config.seed, 2**20]).bytes(16).hex())
        if resume:
            state = load_checkpoint(ckpt_path, require=TRAINING_KEYS)
            recording_id = load_training_state(
                state,
                ckpt_path,
                replay_path,
                config,
                RESUMABLE_CHANGES,
                q_net,
                target,
                optimizer,
                replay,
            )
            counters.update(state["counters"])
            restore_rng(state["rng"], rng)
            log.info("resumed %s at episode %d", ckpt_path, counters["episode"])
        elif config.init_from is not None:
            init = Path(config.init_from)
            start = network_from_checkpoint(load_checkpoint(init), init)
            for name in ("lstm_hidden", "time_input"):
                if getattr(start, name) != getattr(config, name):
                    raise CheckpointError(
                        f"{init}: its network has {name} {getattr(start, name)}, "
                        f"this run {getattr(config, name)}"
                    )
            if start.coverage_input and not config.coverage_input:
                raise CheckpointError(f"{init}: its network reads the coverage, this run's not")
            q_net.load_state_dict(widened(start, q_net))
            target.load_state_dict(q_net.state_dict())
            log.info("network initialised from %s", config.init_from)
        averages = WeightAverages(q_net, config.averages)
        if resume:
            for key in averages.load(state.get("averaged"), q_net):
                log.info("average %s starts at the resumed network", key)
        train_log = TrainLog(
            out_dir, recording_id, counters["episode"] if resume else None, rerun=config.rerun
        )
        envs = [OrbitEnv(config.env_config()) for _ in range(config.n_envs)]
        evaluator: Evaluator | None = None
        fixed_space = None
        if config.fixed_scene is not None:
            from sitl.scene import render_space

            scene = replace(envs[0].config.scene, n_obs=(config.curriculum[0],) * 2)
            fixed_space = render_space(scene, config.fixed_scene)
        last = min(config.episodes, stop_after or config.episodes)
        saved_token = state["replay_token"] if resume else None
        replay_dirty = False  # the replay is ahead of the snapshot (between the two below)
        bar = tqdm(
            total=config.episodes,
            initial=counters["episode"],
            unit="episode",
            desc="train",
            disable=not progress,
        )

        def checkpoint(snap: dict[str, Any]) -> None:
            nonlocal saved_token
            if replay_dirty:
                log.error("no checkpoint: the replay changed after the last consistent state")
                return
            if saved_token != snap["replay_token"]:  # the replay changes only between rounds
                replay.save(replay_path, {"token": np.array(snap["replay_token"])})
                saved_token = snap["replay_token"]
            save_checkpoint(snap, ckpt_path)
            log.debug("checkpoint at episode %d", snap["counters"]["episode"])

        def update() -> float:
            batch = to_tensors(replay.sample(config.batch, rng))
            loss = td_loss(
                q_net, target, batch, config.gamma, config.demo_weight, config.demo_margin
            )
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(q_net.parameters(), config.max_grad_norm)
            optimizer.step()
            averages.update(q_net)
            counters["updates"] += 1
            if counters["updates"] % config.target_update_every == 0:
                target.load_state_dict(q_net.state_dict())
            return float(loss.detach())

        snapshot = checkpoint_state(
            q_net, target, optimizer, counters, rng, config, recording_id, averages.state()
        )
        if not resume:
            checkpoint(snapshot)
        try:
            while counters["episode"] < last and not stop.requested:
                # -- one round: n_envs episodes side by side ---------------------------------
                first = counters["episode"]
                ids = list(range(first, min(first + config.n_envs, config.episodes)))
                round_start = time.perf_counter()
                obs, infos, staged, results = [], [], [[] for _ in ids], [None] * len(ids)
                guides = [guide_for(config, e) for e in ids]
                for j, e in enumerate(ids):
                    reset_seed, options = reset_arguments(config, e, fixed_space)
                    o, info = envs[j].reset(seed=reset_seed, options=options)
                    obs.append(o)
                    infos.append(info)
                returns, lstm_state, losses = [0.0] * len(ids), None, []
                while any(r is None for r in results):
                    if stop.requested:
                        raise KeyboardInterrupt
                    images, positions, scalars = observation_tensors(obs)
                    before = stored_states(lstm_state, len(ids), state_size)
                    with torch.no_grad():
                        q, lstm_state = q_net(images, positions, lstm_state, **scalars)
                    allowed = allowed_actions(images[:, 0])
                    greedy = masked(q[:, 0], allowed).argmax(dim=1).tolist()
                    for j, e in enumerate(ids):
                        if results[j] is not None:
                            continue  # this episode is over: it waits for the round's end
                        if guides[j] is not None:
                            action = guides[j].act(obs[j], infos[j])
                        elif rng.random() < epsilon_at(config, e):
                            choices = torch.nonzero(allowed[j]).flatten().tolist()
                            action = choices[int(rng.integers(len(choices)))]
                        else:
                            action = greedy[j]
                        next_obs, r, terminated, truncated, info = envs[j].step(action)
                        staged[j].append((obs[j], action, r, terminated, before[j]))
                        obs[j], infos[j], returns[j] = next_obs, info, returns[j] + r
                        counters["env_steps"] += 1
                        counters["credit"] += 1
                        if terminated or truncated:
                            staged[j].append(next_obs)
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
                    if replay.transitions < config.learning_starts:
                        counters["credit"] = 0  # no backlog of updates before learning starts
                    while counters["credit"] >= config.train_every:
                        counters["credit"] -= config.train_every
                        losses.append(update())

                # -- the round is over: replay, logs, evaluation, checkpoint ------------------
                replay_dirty = True
                for j, e in enumerate(ids):
                    *transitions, final = staged[j]
                    for o, a, r, d, h_c in transitions:
                        replay.add(o, a, r, d, e, demo=guides[j] is not None, state=h_c)
                    replay.add_final(final, episode_id=e)
                counters["episode"] += len(ids)
                elapsed = time.perf_counter() - round_start
                round_steps = sum(res["steps"] for res in results)
                for j, e in enumerate(ids):
                    lo, hi = n_obs_at(config, e)
                    train_log.episode(
                        {
                            **results[j],
                            "episode": e,
                            "epsilon": epsilon_at(config, e),
                            "guided": int(guides[j] is not None),
                            "loss": float(np.mean(losses)) if losses else float("nan"),
                            "n_obs_lo": lo,
                            "n_obs_hi": hi,
                            "updates": counters["updates"],
                            "env_steps": counters["env_steps"],
                            "steps_per_s": round_steps / elapsed,
                        }
                    )
                bar.update(len(ids))
                bar.set_postfix(
                    ret=f"{np.mean([r['return'] for r in results]):.2f}",
                    eps=f"{epsilon_at(config, ids[-1]):.2f}",
                    sps=f"{round_steps / elapsed:.1f}",
                )
                done = counters["episode"]
                if crossed(config.eval_every, first, done):
                    evaluator = evaluator or Evaluator(config)
                    train_log.evaluation({"episode": done, **evaluator(q_net)})
                snapshot = checkpoint_state(
                    q_net, target, optimizer, counters, rng, config, recording_id,
                    averages.state(),
                )  # fmt: skip
                replay_dirty = False
                if crossed(config.snapshot_every, first, done):
                    averages.snapshot(q_net, out_dir / "snapshots", done)
                if crossed(config.checkpoint_every, first, done):
                    checkpoint(snapshot)
        except KeyboardInterrupt:
            log.warning(
                "interrupted: the checkpoint holds episode %d; resume to redo the rest",
                snapshot["counters"]["episode"],
            )
        finally:
            checkpoint(snapshot)
            train_log.close()
            bar.close()
    log.info("trained %d episodes; checkpoint %s", snapshot["counters"]["episode"], ckpt_path)
    return ckpt_path


__all__ = ["RESUMABLE_CHANGES", "TrainConfig", "train"]
