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
from dataclasses import replace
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
from agent.config import TrainConfig
from agent.dqn import QNetwork, allowed_actions, masked, td_loss
from agent.env import OrbitEnv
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
    the trainee's two): its LSTM weights on them start at zero, so ``net`` acts exactly as
    ``start``."""
    weights = start.state_dict()
    missing = net.input_width() - start.input_width()
    if missing <= 0:
        return weights
    key = "lstm.weight_ih_l0"
    w = weights[key]
    weights[key] = torch.cat([w, torch.zeros(w.shape[0], missing, dtype=w.dtype)], dim=1)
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
            trainee_input=config.trainee_input,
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
            if start.trainee_input and not config.trainee_input:
                raise CheckpointError(
                    f"{init}: its network reads the trainee input, this run's not"
                )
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
            from scenes.scene import render_space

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
                            action = guides[j].act(obs[j])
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


__all__ = ["RESUMABLE_CHANGES", "train"]
