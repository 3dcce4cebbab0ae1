"""Evaluation harness: every strategy on the same episodes, scored as the paper's tables are.

The paper (Section 5) compares strategies by final AP ``P_T``, interactions ``sum u`` and the mean
incremental training benefit ``ITB(1, T) = (P_T - P_1) / sum_{x=1..T} u_x``. Its tables are
*ratios of episode means* (Eq. 2 applied to the episode-averaged curves; see REFERENCE.md
section 1), not means of per-episode ratios, so :func:`summarize` reports that as ``itb`` and
the mean of ratios only alongside, as ``itb_per_episode_mean``: the two differ whenever
interactions and gains vary between episodes, and only the first reproduces the tables.

Episodes are planned before anything runs (:func:`plan_episodes`) so that every strategy sees
the same scenes, start views and trainee randomness, in any process: a plan item fully
determines its episode, which is what lets ``workers > 1`` give results identical to one worker.
"""

from __future__ import annotations

import concurrent.futures
import functools
import logging
import multiprocessing
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from agent.config import ClusterConfig, EvalConfig
from agent.env import OrbitEnv
from agent.idle import LapGuard
from agent.intervals import padded_curves
from agent.oracle import OraclePolicy
from agent.policies import Policy, make_policy
from agent.report import format_table, write_results
from orbit.geometry import OrbitConfig
from scenes.seeds import EPISODE_SEED_STRIDE

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PlanItem:
    """Everything that decides one episode apart from the strategy."""

    index: int
    seed: int
    """Seed of ``env.reset`` (the trainee's randomness)."""
    policy_seed: int
    """Seed of the policy (the random baseline), independent of the environment's stream."""
    start_view: int
    scene_seed: int | None = None
    """Simulated scene seed; None for a recorded scene."""
    scene: str | None = None
    """Recorded scene directory; None for a simulated scene."""

    def options(self, spaces: dict[str, Any]) -> dict[str, Any]:
        """``env.reset`` options; ``spaces`` maps recorded scene dirs to loaded spaces."""
        if self.scene is not None:
            return {"space": spaces[self.scene], "start_view": self.start_view}
        return {"scene_seed": self.scene_seed, "start_view": self.start_view}


def _derived(seed: int, stream: int) -> int:
    """A seed for ``stream`` of episode ``seed``, independent of the env's own generator
    (gymnasium seeds ``np_random`` from ``seed`` itself, so reusing it would correlate)."""
    return int(np.random.SeedSequence([seed, stream]).generate_state(1)[0])


def plan_episodes(config: EvalConfig, n_views: int | None = None) -> list[PlanItem]:
    """The episodes every strategy runs, in order.

    Simulated: episode ``i`` has seed ``seed * 1000 + i`` (far below the pretraining seeds at
    10,000,000), the scene of that seed and a random start view drawn from it. Recorded: each
    scene directory from ``starts`` evenly spaced start views (0, 6, 12, ... for 5 of 30).
    """
    n = n_views or OrbitConfig().n_views
    base = config.seed * EPISODE_SEED_STRIDE
    if not config.scenes:
        return [
            PlanItem(
                index=i,
                seed=base + i,
                policy_seed=_derived(base + i, 1),
                start_view=int(np.random.default_rng(_derived(base + i, 2)).integers(n)),
                scene_seed=base + i,
            )
            for i in range(config.episodes)
        ]
    items = []
    for scene in config.scenes:
        for j in range(config.starts):
            k = len(items)
            items.append(
                PlanItem(
                    index=k,
                    seed=base + k,
                    policy_seed=_derived(base + k, 1),
                    start_view=j * n // config.starts,
                    scene=str(scene),
                )
            )
    return items


def check_strategies(strategies: tuple[str, ...], checkpoint: str | None) -> None:
    """Raise ValueError naming the first strategy that cannot be built (the agent's checkpoint
    is loaded here, so a bad file fails before any episode runs)."""
    for name in strategies:
        if name != "oracle":  # the oracle needs an env; its name alone is valid
            make_policy(name, checkpoint=checkpoint)


def check_scenes(scenes: tuple[str, ...], n_views: int, size: int = 128) -> dict[str, Any]:
    """Load recorded scenes (raises orbit.coco.RecordingError, a ValueError, on a bad one).

    Views are centre-cropped and resized to ``size`` square (orbit.space.square_resized): a
    surveyed orbit keeps its camera's native frames, the trainee wants the simulator's size.
    """
    from orbit.coco import RecordingError, read_space
    from orbit.space import square_resized

    spaces = {}
    for scene in scenes:
        space = square_resized(read_space(Path(scene)), size)
        if space.n_views != n_views:
            raise RecordingError(f"{scene}: has {space.n_views} views, the orbit {n_views}")
        spaces[str(scene)] = space
    return spaces


def build_policy(
    name: str, env: OrbitEnv, checkpoint: str | None = None, guard: LapGuard | None = None
) -> Policy:
    """A fresh policy for one episode; ``"agent"`` loads the learned agent from ``checkpoint``
    (with the lap ``guard``), and the oracle looks ahead in ``env``."""
    if name == "oracle":
        return OraclePolicy(env)
    return make_policy(name, checkpoint=checkpoint, guard=guard)


def run_episode(
    strategy: str,
    env: OrbitEnv,
    policy: Policy,
    plan_item: PlanItem,
    spaces: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Run one episode to the budget (or the step cap); returns its raw curves.

    ``P`` is [P_0..P_t] and ``u`` [u_1..u_t] with t = T unless the episode was truncated, in
    which case ``truncated`` is true and :func:`summarize` pads the curves. ``tracked[k]`` says
    whether a box was tracked when action ``k`` was chosen (behaviour analysis needs it: a stay
    or move trains only then).
    """
    observation, info = env.reset(seed=plan_item.seed, options=plan_item.options(spaces or {}))
    policy.reset(seed=plan_item.policy_seed)
    done, tracked = False, []
    while not done:
        tracked.append(info["tracked_box"] is not None)
        observation, _, terminated, truncated, info = env.step(policy.act(observation))
        done = terminated or truncated
    return {
        "strategy": strategy,
        "index": plan_item.index,
        "seed": plan_item.seed,
        "scene_seed": plan_item.scene_seed,
        "scene": plan_item.scene,
        "start_view": plan_item.start_view,
        "P": [float(p) for p in env.P],
        "u": [int(x) for x in env.u],
        "actions": [int(a) for a in env.actions],
        "tracked": tracked,
        "truncated": len(env.u) < env.config.budget,
    }


def _ratio(num: float, den: float) -> float | None:
    return None if den <= 0 else float(num / den)


def summarize(episodes: list[dict[str, Any]], budget: int) -> dict[str, Any]:
    """Averages over episodes, the paper's way (see the module docstring).

    A truncated episode (fewer than ``budget`` timed steps) is padded with its last P and u = 0,
    i.e. it keeps its final AP and asks no more. ``itb`` is (mean P_T - mean P_1) / mean sum u;
    ``itb_per_episode_mean`` averages per-episode ratios over the episodes that asked at least
    once (a ratio with sum u = 0 is undefined); ``itb_skipped`` counts those left out.
    ``itb_curve[i - 1]`` is ITB(1, i) of the averaged curves. Undefined ratios are None.
    """
    if not episodes:
        raise ValueError("summarize needs at least one episode")
    t = budget
    p_arr, u_arr = padded_curves(episodes, t)
    truncated = sum(len(ep["u"]) < t for ep in episodes)
    mean_p = p_arr.mean(axis=0)
    mean_u_cum = np.cumsum(u_arr, axis=1).mean(axis=0)
    sums = u_arr.sum(axis=1)
    per_episode = [(p_arr[k, t] - p_arr[k, 1]) / sums[k] for k in range(len(p_arr)) if sums[k] > 0]
    return {
        "P_T": float(mean_p[t]),
        "P_0": float(mean_p[0]),
        "P_1": float(mean_p[1]),
        "sum_u": float(sums.mean()),
        "itb": _ratio(mean_p[t] - mean_p[1], sums.mean()),
        "itb_per_episode_mean": float(np.mean(per_episode)) if per_episode else None,
        "itb_skipped": len(p_arr) - len(per_episode),
        "truncated": truncated,
        "mean_P": mean_p.tolist(),
        "mean_u_cum": mean_u_cum.tolist(),
        "itb_curve": [_ratio(mean_p[i] - mean_p[1], mean_u_cum[i - 1]) for i in range(1, t + 1)],
        "episodes": list(episodes),
    }


def add_imp_vs_random(strategies: dict[str, dict[str, Any]]) -> None:
    """Set each summary's ``imp_vs_random`` = itb / random's itb (None without random)."""
    base = strategies.get("random", {}).get("itb")
    for summary in strategies.values():
        itb = summary["itb"]
        summary["imp_vs_random"] = None if itb is None or not base else float(itb / base)


AGENT_ONLY: dict[str, Any] = {"lap_moves": 0, "lap_confidence": 0.0}
"""EvalConfig fields that change the learned agent alone, with the value of evaluations made
before they existed (no lap guard): a merge takes them from the agent's part."""

ADDED_SETTINGS: dict[str, Any] = {
    "props": [0, 0],
    "part_check": False,
    "part_offset": 0.0,
    "count_stays": True,
}
"""EvalConfig fields added after evaluations were made, with the value those had (as
``results.json`` spells it): an evaluation made before one was added still merges."""


def merge_results(parts: list[dict[str, Any]]) -> dict[str, Any]:
    """One evaluation from ``parts`` (``results.json`` contents) that ran different strategies
    on the same plan, for example a newly trained agent against baselines evaluated before:
    the episodes are the same, so the tables and the paired intervals are as if run together.
    ValueError if the plans or the settings differ, or a strategy is in two parts."""
    if not parts:
        raise ValueError("nothing to merge")

    def settings(results: dict[str, Any]) -> dict[str, Any]:
        ignored = ("strategies", "checkpoint", "workers", *AGENT_ONLY)
        config = {**ADDED_SETTINGS, **results["config"]}
        return {k: v for k, v in config.items() if k not in ignored}

    first, strategies = parts[0], {}
    agent_settings = {"checkpoint": first["config"].get("checkpoint")}
    expected = settings(first)
    for k, part in enumerate(parts):
        if part.get("plan") != first.get("plan") or settings(part) != expected:
            given = settings(part)
            differ = sorted(key for key in expected if expected[key] != given.get(key))
            raise ValueError(f"evaluation {k + 1} ran another plan than the first ({differ})")
        for name, summary in part["strategies"].items():
            if name in strategies:
                raise ValueError(f"strategy {name} is in more than one evaluation")
            strategies[name] = summary
        if "agent" in part["strategies"]:  # the agent's settings are those of its part
            agent_settings = {"checkpoint": part["config"].get("checkpoint")}
            agent_settings |= {k: part["config"].get(k, v) for k, v in AGENT_ONLY.items()}
    add_imp_vs_random(strategies)
    config = dict(first["config"], strategies=list(strategies), **agent_settings)
    return {"config": config, "plan": first.get("plan"), "strategies": strategies}


# -- running ---------------------------------------------------------------------------------
@dataclass
class EpisodeRunner:
    """One process's environment and loaded scenes, reused across its jobs."""

    config: EvalConfig
    spaces: dict[str, Any] = field(default_factory=dict)
    env: OrbitEnv | None = None

    def run(self, strategy: str, item: PlanItem) -> dict[str, Any]:
        if self.env is None:
            self.env = OrbitEnv(self.config.env_config())
        if item.scene is not None and item.scene not in self.spaces:
            cfg = self.env.config
            self.spaces.update(check_scenes((item.scene,), cfg.orbit.n_views, cfg.scene.image_size))
        policy = build_policy(
            strategy, self.env, self.config.checkpoint, guard=self.config.lap_guard()
        )
        return run_episode(strategy, self.env, policy, item, self.spaces)


_WORKER: EpisodeRunner | None = None


def _init_worker(config: EvalConfig) -> None:
    import torch

    global _WORKER
    torch.set_num_threads(1)  # the pool is the parallelism; threads would only contend
    _WORKER = EpisodeRunner(config)


def _worker_job(strategy: str, item: PlanItem) -> dict[str, Any]:
    assert _WORKER is not None, "worker not initialised"
    return _WORKER.run(strategy, item)


def evaluate(
    config: EvalConfig, progress: bool = True, cluster: ClusterConfig | None = None
) -> dict[str, Any]:
    """Run every strategy on the planned episodes; returns ``{"config", "strategies"}``.

    ``config.workers`` > 1 runs episodes in a local process pool; ``cluster`` on a Ray
    cluster (:mod:`agent.cluster`). Either way the results are those of one worker."""
    env_config = config.env_config()
    check_strategies(config.strategies, config.checkpoint)
    spaces = check_scenes(config.scenes, env_config.orbit.n_views, env_config.scene.image_size)
    plan = plan_episodes(config, env_config.orbit.n_views)
    jobs = [(s, item) for s in config.strategies for item in plan]
    done: dict[tuple[str, int], dict[str, Any]] = {}
    bar = tqdm(total=len(jobs), desc="evaluate", unit="episode", disable=not progress)
    if cluster is not None:
        from agent.cluster import connected, evaluate_on_ray

        with connected(cluster):
            done = evaluate_on_ray(
                functools.partial(EpisodeRunner, config), cluster, jobs, bar.update
            )
    elif config.workers == 1:
        runner = EpisodeRunner(config, spaces=spaces)
        for strategy, item in jobs:
            done[strategy, item.index] = runner.run(strategy, item)
            bar.update()
    else:
        # spawn: forking a process that has already run torch's thread pool can deadlock.
        with concurrent.futures.ProcessPoolExecutor(
            max_workers=min(config.workers, len(jobs)),
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_worker,
            initargs=(config,),
        ) as pool:
            futures = {pool.submit(_worker_job, s, item): (s, item.index) for s, item in jobs}
            for future in concurrent.futures.as_completed(futures):
                done[futures[future]] = future.result()
                bar.update()
    bar.close()
    strategies = {
        s: summarize([done[s, item.index] for item in plan], config.budget)
        for s in config.strategies
    }
    add_imp_vs_random(strategies)
    for name, summary in strategies.items():
        log.info(
            "%s: P_T %.3f, sum u %.2f, ITB %s, truncated %d",
            name,
            summary["P_T"],
            summary["sum_u"],
            summary["itb"],
            summary["truncated"],
        )
    return {
        "config": asdict(config),
        "plan": [asdict(item) for item in plan],
        "strategies": strategies,
    }


__all__ = [
    "EpisodeRunner",
    "PlanItem",
    "add_imp_vs_random",
    "build_policy",
    "evaluate",
    "format_table",
    "merge_results",
    "plan_episodes",
    "run_episode",
    "summarize",
    "write_results",
]
