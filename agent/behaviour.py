"""What a strategy actually does in its evaluated episodes: where it asks, stays and moves.

ITB says how well a strategy spends the operator's attention, not how. These statistics are the
evidence behind claims such as "the agent avoids asking at obstructed views" or "it trains
repeatedly after each label": they replay each logged episode's actions over its scene (the
views visited follow from the start view and the moves) and relate them to the scene's truth.
They need only a ``results.json`` from ``curiosity evaluate`` and the scenes it names, which are
re-rendered from their seeds (simulated) or loaded (recorded), so any run can be analysed later.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from agent.idle import idle_point
from agent.steps import LEFT, REQUEST, RIGHT, STAY
from orbit.geometry import OrbitConfig
from orbit.space import ExplorationSpace

ACTION_NAMES = {STAY: "stay", REQUEST: "ask", LEFT: "left", RIGHT: "right"}


def visited_views(start_view: int, actions: list[int], orbit: OrbitConfig) -> list[int]:
    """The view the drone is at when it takes each action (left is counter-clockwise)."""
    views, view = [], start_view
    for action in actions:
        views.append(view)
        if action in (LEFT, RIGHT):
            view = orbit.neighbour(view, 1 if action == LEFT else -1)
    return views


def _runs_after_asks(actions: list[int]) -> list[int]:
    """Length of the run of stays that follows each ask (the tracker's free training)."""
    runs = []
    for k, action in enumerate(actions):
        if action == REQUEST:
            n = 0
            while k + 1 + n < len(actions) and actions[k + 1 + n] == STAY:
                n += 1
            runs.append(n)
    return runs


def episode_behaviour(
    episode: dict[str, Any], space: ExplorationSpace, orbit: OrbitConfig
) -> dict[str, Any]:
    """Counts of one episode: actions, and where (subject visible or not) it asked and stayed."""
    actions = [int(a) for a in episode["actions"]]
    views = visited_views(int(episode["start_view"]), actions, orbit)
    has_subject = space.has_subject
    asked = [v for v, a in zip(views, actions, strict=True) if a == REQUEST]
    stayed = [v for v, a in zip(views, actions, strict=True) if a == STAY]
    return {
        **_idle_behaviour(episode, actions),
        "counts": {name: actions.count(a) for a, name in ACTION_NAMES.items()},
        "asks_visible": int(sum(bool(has_subject[v]) for v in asked)),
        "asks": len(asked),
        "asked_views": len(set(asked)),
        "stays_visible": int(sum(bool(has_subject[v]) for v in stayed)),
        "stays": len(stayed),
        "visited_visible": int(sum(bool(has_subject[v]) for v in views)),
        "visited": len(views),
        "distinct_views": len(set(views)),
        "stays_after_ask": _runs_after_asks(actions),
        "views_with_subject": int(has_subject.sum()),
        "n_views": space.n_views,
    }


def _idle_behaviour(episode: dict[str, Any], actions: list[int]) -> dict[str, Any]:
    """What happened after the strategy became idle (agent.idle), if the episode logged what
    was tracked at each action (results written before it did not)."""
    if "tracked" not in episode:
        return {
            "idle_known": 0,
            "idle": 0,
            "timed": 0,
            "time_after_idle": 0,
            "asks_after_idle": 0,
            "ap_change_after_idle": 0.0,
        }
    p = episode["P"]
    point = idle_point(actions, [bool(t) for t in episode["tracked"]])
    k, time = point if point is not None else (len(actions), len(p) - 1)
    return {
        "idle_known": 1,
        "idle": int(point is not None),
        "timed": len(p) - 1,
        "time_after_idle": len(p) - 1 - time,
        "asks_after_idle": actions[k + 1 :].count(REQUEST),
        "ap_change_after_idle": float(p[-1] - p[time]),
    }


def _share(num: float, den: float) -> float | None:
    return None if den == 0 else float(num / den)


def summarize_behaviour(per_episode: list[dict[str, Any]]) -> dict[str, Any]:
    """Pooled statistics of a strategy's episodes (shares of all its actions, not means)."""
    total = {
        k: sum(e[k] for e in per_episode)
        for k in per_episode[0]
        if k not in ("counts", "stays_after_ask")
    }
    counts = {name: sum(e["counts"][name] for e in per_episode) for name in ACTION_NAMES.values()}
    n_actions = sum(counts.values())
    after = [n for e in per_episode for n in e["stays_after_ask"]]
    return {
        "action_share": {k: _share(v, n_actions) for k, v in counts.items()},
        "asks_per_episode": total["asks"] / len(per_episode),
        "ask_at_visible": _share(total["asks_visible"], total["asks"]),
        "visited_visible": _share(total["visited_visible"], total["visited"]),
        "scene_visible": total["views_with_subject"] / total["n_views"],
        "stay_at_visible": _share(total["stays_visible"], total["stays"]),
        "repeat_asks": _share(total["asks"] - total["asked_views"], total["asks"]),
        "stays_after_ask_mean": float(np.mean(after)) if after else None,
        "distinct_views_per_episode": total["distinct_views"] / len(per_episode),
        "idle_episodes": _share(total["idle"], total["idle_known"]),
        "time_after_idle": _share(total["time_after_idle"], total["timed"]),
        "asks_after_idle": total["asks_after_idle"] if total["idle_known"] else None,
        "ap_change_after_idle": _share(total["ap_change_after_idle"], total["idle"]),
    }


def behaviour(
    results: dict[str, Any],
    space_of: Callable[[dict[str, Any]], ExplorationSpace],
    orbit: OrbitConfig | None = None,
) -> dict[str, dict[str, Any]]:
    """Per strategy, :func:`summarize_behaviour` of its episodes; ``space_of(episode)`` gives
    the scene an episode ran in (see :func:`scene_loader`)."""
    orbit = orbit or OrbitConfig()
    out = {}
    for name, summary in results["strategies"].items():
        rows = [episode_behaviour(ep, space_of(ep), orbit) for ep in summary["episodes"]]
        out[name] = summarize_behaviour(rows)
    return out


def scene_loader(config: dict[str, Any]) -> Callable[[dict[str, Any]], ExplorationSpace]:
    """``space_of`` for the results of ``curiosity evaluate`` run with ``config``: recorded scenes
    are loaded, simulated ones re-rendered from their seeds (cached: strategies share them)."""
    from agent.evaluate import check_scenes
    from scenes.scene import render_space
    from scenes.world import SceneConfig

    scene = SceneConfig(
        n_obs=tuple(config["n_obs"]),
        decoys=int(config["decoys"]),
        style=config.get("style", "flat"),
        texture_dir=config.get("texture_dir"),
        props=tuple(config.get("props", (0, 0))),
    )
    cache: dict[Any, ExplorationSpace] = {}

    def space_of(episode: dict[str, Any]) -> ExplorationSpace:
        key = episode["scene"] or episode["scene_seed"]
        if key not in cache:  # recorded scenes load exactly as the evaluation loaded them
            cache[key] = (
                check_scenes((key,), scene.orbit.n_views, scene.image_size)[key]
                if episode["scene"]
                else render_space(scene, int(episode["scene_seed"]))
            )
        return cache[key]

    return space_of


def format_behaviour(stats: dict[str, dict[str, Any]]) -> str:
    """A markdown table: one row per strategy."""

    def pct(v: float | None) -> str:
        return "n/a" if v is None else f"{100 * v:.0f}%"

    header = [
        "Strategy",
        "stay",
        "ask",
        "move",
        "asks/episode",
        "asks at visible views",
        "visited views visible",
        "repeat asks",
        "stays after an ask",
        "views seen",
        "idle episodes",
        "steps after idle",
        "asks after idle",
    ]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name, s in stats.items():
        share = s["action_share"]
        move = None if share["left"] is None else share["left"] + share["right"]
        after = s["stays_after_ask_mean"]
        row = [
            name,
            pct(share["stay"]),
            pct(share["ask"]),
            pct(move),
            f"{s['asks_per_episode']:.2f}",
            pct(s["ask_at_visible"]),
            pct(s["visited_visible"]),
            pct(s["repeat_asks"]),
            "n/a" if after is None else f"{after:.1f}",
            f"{s['distinct_views_per_episode']:.1f}",
            pct(s["idle_episodes"]),
            pct(s["time_after_idle"]),
            "n/a" if s["asks_after_idle"] is None else str(s["asks_after_idle"]),
        ]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def write_behaviour(results: dict[str, Any], out_dir: Path) -> Path:
    """``behaviour.md`` (the table) and ``behaviour.json`` under ``out_dir``; returns the table."""
    import json

    stats = behaviour(results, scene_loader(results["config"]))
    out_dir = Path(out_dir)
    (out_dir / "behaviour.json").write_text(json.dumps(stats, indent=1))
    path = out_dir / "behaviour.md"
    path.write_text(format_behaviour(stats))
    return path


__all__ = [
    "behaviour",
    "episode_behaviour",
    "format_behaviour",
    "scene_loader",
    "visited_views",
    "write_behaviour",
]
