"""The schedule of a training run: what each episode gets, as a function of the run seed and
the episode index alone.

Its exploration rate, its obstacle level (the curriculum), its scene and reset seeds, its
decoys and whether a guide plays it all follow from ``(config, episode)``, never from state
carried between episodes, so that any round of any run, resumed or not, sees the same episodes.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from agent.policies import Policy, make_policy
from scenes.seeds import SCENE_SEEDS

if TYPE_CHECKING:
    from agent.config import TrainConfig


def epsilon_at(config: TrainConfig, episode: int) -> float:
    """Exploration rate of ``episode``: linear decay, then constant."""
    frac = min(1.0, episode / max(1.0, config.epsilon_fraction * config.episodes))
    return config.epsilon_start + frac * (config.epsilon_end - config.epsilon_start)


def n_obs_at(config: TrainConfig, episode: int) -> tuple[int, int]:
    """The curriculum: the obstacle range episode ``episode`` draws its scene from."""
    lo, hi = config.curriculum
    level = round(lo + (hi - lo) * episode / max(1, config.episodes - 1))
    return max(0, level - config.curriculum_spread), level


def episode_seeds(config: TrainConfig, episode: int) -> tuple[int, int]:
    """(env reset seed, scene seed) of a training episode: a function of the run seed and the
    episode alone, so that any round of any run (resumed or not) sees the same episodes."""
    rng = np.random.default_rng([config.seed, episode])
    return int(rng.integers(2**31 - 1)), int(rng.integers(*SCENE_SEEDS))


def guide_for(config: TrainConfig, episode: int) -> Policy | None:
    """The rule that plays ``episode`` (reset for it), or None where the agent plays: a
    function of the run seed and the episode alone, like the episode's scene."""
    if not config.guides:
        return None
    rng = np.random.default_rng([config.seed, episode, 1])
    if rng.random() >= config.guide_fraction:
        return None
    guide = make_policy(config.guides[int(rng.integers(len(config.guides)))])
    guide.reset(seed=int(rng.integers(2**31 - 1)))
    return guide


def reset_arguments(
    config: TrainConfig, episode: int, fixed_space: Any = None
) -> tuple[int, dict[str, Any]]:
    """``env.reset``'s seed and options for a training episode."""
    reset_seed, scene_seed = episode_seeds(config, episode)
    if fixed_space is not None:
        return reset_seed, {"space": fixed_space, "scene_seed": config.fixed_scene}
    lo, hi = config.decoys  # a stream of its own, so 0-0 leaves every other draw as it was
    decoys = int(np.random.default_rng([config.seed, episode, 2]).integers(lo, hi + 1))
    options = {"scene_seed": scene_seed, "n_obs": n_obs_at(config, episode), "decoys": decoys}
    if config.budgets:  # likewise a stream of its own
        pick = np.random.default_rng([config.seed, episode, 3]).integers(len(config.budgets))
        options["budget"] = config.budgets[int(pick)]
    return reset_seed, options


def crossed(every: int, before: int, done: int) -> bool:
    """Whether a round that took the episode count from ``before`` to ``done`` passed a
    multiple of ``every`` (0: never); rounds of ``n_envs`` episodes need not land on one."""
    return every > 0 and done // every > before // every


__all__ = ["crossed", "episode_seeds", "epsilon_at", "guide_for", "n_obs_at", "reset_arguments"]
