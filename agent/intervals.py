"""Bootstrap 95% intervals for an evaluation: P_T, ITB, and the agent's ITB ratios.

Fifteen episodes, or three scenes from five starts, make every table figure noisy, and a ratio
of two ITBs noisier still. The intervals here resample the episodes with replacement, the same
draw for every strategy: all strategies ran the same plan (scene, start view and trainee seed
per episode), so a paired resample keeps that pairing, and a ratio's interval measures how
much the comparison, not each strategy alone, depends on the episodes drawn. With recorded
scenes the resample is stratified by scene (each scene keeps its number of episodes), since
scenes differ far more than starts, and per-scene rows are given beside the pooled one.

ITB is computed on each resample as the table does, ``(mean P_T - mean P_1) / mean sum u``;
a resample in which a strategy never asks has no ITB and is left out of its interval.
"""

from __future__ import annotations

from typing import Any

import numpy as np

RESAMPLES = 2000
PRIVILEGED = ("agent", "oracle")
"""Strategies that are not non-learned baselines: the learned agent and the simulator oracle."""


def padded_curves(episodes: list[dict[str, Any]], budget: int) -> tuple[np.ndarray, np.ndarray]:
    """(n, T + 1) P and (n, T) u of ``episodes``; a truncated episode (fewer than ``budget``
    timed steps) is padded with its last P and u = 0: it keeps its final AP and asks no more.
    ValueError for curves of the wrong lengths."""
    curves, asks = [], []
    for ep in episodes:
        p, u = list(ep["P"]), list(ep["u"])
        if len(p) != len(u) + 1 or len(u) > budget:
            raise ValueError(f"episode {ep.get('seed')}: {len(p)} P and {len(u)} u for T={budget}")
        curves.append(p + [p[-1]] * (budget - len(u)))
        asks.append(u + [0] * (budget - len(u)))
    return np.asarray(curves, dtype=float), np.asarray(asks, dtype=float)


def scene_name(episode: dict[str, Any]) -> str:
    """The recorded scene directory's name an episode ran on ("" for a simulated scene)."""
    return str(episode.get("scene") or "").rstrip("/").split("/")[-1]


def final_p(results: dict[str, Any], name: str) -> tuple[list[dict[str, Any]], np.ndarray]:
    """Strategy ``name``'s episodes in plan order and their P_T (truncated ones padded)."""
    t = int(results["config"]["budget"])
    episodes = sorted(results["strategies"][name]["episodes"], key=lambda e: e["index"])
    return episodes, padded_curves(episodes, t)[0][:, t]


def _per_episode(results: dict[str, Any]) -> tuple[dict[str, dict[str, np.ndarray]], list[str]]:
    """Per strategy, aligned by plan index: P_T, P_T - P_1 and sum u of every episode; and each
    episode's scene name ("" for simulated scenes)."""
    t = int(results["config"]["budget"])
    out, scenes = {}, None
    for name, summary in results["strategies"].items():
        episodes = sorted(summary["episodes"], key=lambda e: e["index"])
        p, u = padded_curves(episodes, t)
        out[name] = {"P_T": p[:, t], "gain": p[:, t] - p[:, 1], "u": u.sum(axis=1)}
        names = [scene_name(e) for e in episodes]
        if scenes is not None and names != scenes:
            raise ValueError(f"strategy {name} ran other episodes than the first strategy")
        scenes = names
    return out, scenes or []


def _resamples(groups: list[np.ndarray], rng: np.random.Generator) -> np.ndarray:
    """(RESAMPLES, n) episode indices, resampled within each group."""
    parts = [g[rng.integers(len(g), size=(RESAMPLES, len(g)))] for g in groups]
    return np.concatenate(parts, axis=1)


def _interval(samples: np.ndarray) -> list[float] | None:
    finite = samples[np.isfinite(samples)]
    if len(finite) < 0.5 * len(samples):  # mostly undefined: no interval worth printing
        return None
    lo, hi = np.percentile(finite, [2.5, 97.5])
    return [float(lo), float(hi)]


def _itb(data: dict[str, np.ndarray], idx: np.ndarray) -> np.ndarray:
    u = data["u"][idx].mean(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(u > 0, data["gain"][idx].mean(axis=1) / u, np.nan)


def _summaries(data: dict[str, dict[str, np.ndarray]], idx: np.ndarray) -> dict[str, Any]:
    itbs = {name: _itb(d, idx) for name, d in data.items()}
    rows: dict[str, Any] = {}
    for name, d in data.items():
        row = {"P_T": _interval(d["P_T"][idx].mean(axis=1)), "itb": _interval(itbs[name])}
        if "random" in itbs and name != "random":
            with np.errstate(divide="ignore", invalid="ignore"):
                row["x_random"] = _interval(itbs[name] / itbs["random"])
        rows[name] = row
    baselines = [n for n in data if n not in PRIVILEGED]
    if "agent" in data and baselines:
        # The best baseline is picked on each resample: the ratio to the best of the draw.
        best = np.nanmax(np.stack([itbs[n] for n in baselines]), axis=0)
        with np.errstate(divide="ignore", invalid="ignore"):
            rows["agent"]["x_best"] = _interval(itbs["agent"] / best)
    if "agent" in data and "orbit" in data:
        gap = data["agent"]["P_T"][idx].mean(axis=1) - data["orbit"]["P_T"][idx].mean(axis=1)
        rows["agent"]["P_T_minus_orbit"] = _interval(gap)
    return rows


def bootstrap(results: dict[str, Any], seed: int = 0) -> dict[str, Any]:
    """Intervals pooled over all episodes (``"all"``) and, for recorded scenes, per scene."""
    data, scenes = _per_episode(results)
    rng = np.random.default_rng(seed)
    names = sorted(set(scenes))
    groups = [np.flatnonzero(np.asarray(scenes) == s) for s in names]
    out = {"all": _summaries(data, _resamples(groups, rng))}
    if names != [""]:
        for scene, group in zip(names, groups, strict=True):
            out[scene] = _summaries(data, _resamples([group], rng))
    return out


def worst_episodes(results: dict[str, Any], floor: float = 0.5, orbit_high: float = 0.9) -> str:
    """A table of each strategy's worst episode (lowest P_T), with orbit's P_T on the same
    episode, and how many episodes end below ``floor`` where orbit ends at ``orbit_high`` or
    more: a strategy should never do much worse on a scene than flying round it asking at
    every view. Empty without orbit."""
    if "orbit" not in results["strategies"]:
        return ""
    orbit_p = final_p(results, "orbit")[1]
    lines = [f"### Worst episodes (P_T < {floor} where orbit's P_T >= {orbit_high})", "",
             "| Strategy | worst P_T | episode | orbit's P_T there | below the floor |",
             "|---|---|---|---|---|"]  # fmt: skip
    for name in results["strategies"]:
        episodes, p_t = final_p(results, name)
        k = int(np.argmin(p_t))
        ep = episodes[k]
        scene = scene_name(ep) or f"seed {ep['seed']}"
        bad = int(np.sum((p_t < floor) & (orbit_p >= orbit_high)))
        lines.append(
            f"| {name} | {p_t[k]:.3f} | {scene}, start {ep['start_view']} | {orbit_p[k]:.3f} "
            f"| {bad} of {len(p_t)} |"
        )
    return "\n".join(lines) + "\n"


def _cell(interval: list[float] | None, suffix: str = "") -> str:
    return "n/a" if interval is None else f"{interval[0]:.3g}{suffix} to {interval[1]:.3g}{suffix}"


def format_intervals(intervals: dict[str, Any]) -> str:
    """intervals.md: one table per scene set, one row per strategy."""
    header = "| Strategy | P_T | ITB | x random | agent: x best baseline | agent: P_T - orbit's |"
    blocks = []
    for scene, rows in intervals.items():
        title = "All episodes" if scene == "all" else f"Scene {scene}"
        lines = [f"### {title} (bootstrap 95% intervals, {RESAMPLES} paired resamples)", "",
                 header, "|" + "---|" * 6]  # fmt: skip
        for name, row in rows.items():
            cells = [
                name,
                _cell(row["P_T"]),
                _cell(row["itb"]),
                _cell(row.get("x_random"), "x") if "x_random" in row else "-",
                _cell(row["x_best"], "x") if "x_best" in row else "-",
                _cell(row["P_T_minus_orbit"]) if "P_T_minus_orbit" in row else "-",
            ]
            lines.append("| " + " | ".join(cells) + " |")
        blocks.append("\n".join(lines) + "\n")
    return "\n".join(blocks)
