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

The loop's two halves live in their own modules: :mod:`agent.rounds` plays a round, and
:class:`agent.learner.Learner` owns what is learned and checkpointed. ``curiosity train --ray``
puts the first half on Ray actors (:mod:`agent.distributed`); without it this module runs
exactly as it always has.

Seeds: training scene seeds lie in [1,000,000, 9,000,000), drawn per episode from the run seed
and the episode index, away from ``curiosity evaluate``'s scenes (session seed s uses
s * 1000 + i; session 0 is the test set) and from pretraining's (>= 10,000,000). The periodic
evaluation is ``curiosity evaluate --seed 900`` (scenes 900,000 + i): held out from training,
distinct from the test set.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from agent.config import TrainConfig
from agent.env import OrbitEnv
from agent.learner import RESUMABLE_CHANGES, Learner, widened
from agent.rounds import play_round, round_ids
from agent.schedule import epsilon_at
from agent.training_support import StopRequest, deterministic


def fixed_training_space(config: TrainConfig, env: OrbitEnv) -> object | None:
    """The one scene every episode plays with ``fixed_scene`` (tests, demos), else None."""
    if config.fixed_scene is None:
        return None
    from scenes.scene import render_space

    scene = replace(env.config.scene, n_obs=(config.curriculum[0],) * 2)
    return render_space(scene, config.fixed_scene)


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
    with deterministic(config.threads), StopRequest() as stop:
        # -- setup ---------------------------------------------------------------------------
        learner = Learner(config, out_dir, resume)
        envs = [OrbitEnv(config.env_config()) for _ in range(config.n_envs)]
        fixed_space = fixed_training_space(config, envs[0])
        last = min(config.episodes, stop_after or config.episodes)
        bar = learner.progress_bar("train", progress)
        try:
            while learner.episode < last and not stop.requested:
                # -- one round: n_envs episodes side by side, updating as steps come ---------
                first = learner.episode
                ids = round_ids(config, first)
                played = play_round(
                    learner.q_net, envs, config, ids, learner.rng, fixed_space,
                    on_steps=learner.on_steps, stop=lambda: stop.requested,
                )  # fmt: skip
                # -- the round is over: replay, logs, evaluation, checkpoint ------------------
                learner.finish_round(played)
                bar.update(len(ids))
                bar.set_postfix(
                    ret=f"{sum(r['return'] for r in played.results) / len(ids):.2f}",
                    eps=f"{epsilon_at(config, ids[-1]):.2f}",
                    sps=f"{played.steps / played.elapsed_s:.1f}",
                )
        except KeyboardInterrupt:
            learner.interrupted()
        finally:
            path = learner.close()
            bar.close()
    return path


__all__ = ["RESUMABLE_CHANGES", "fixed_training_space", "train", "widened"]
