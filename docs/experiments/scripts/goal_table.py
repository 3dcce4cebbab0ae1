"""One row per evaluation for issue 24's goal tables: the agent against the best of the
non-learned strategies other than the ask-once rules (``askAstayK...``: the paper's six,
uncertainty, disagreement) and against the best of every non-learned strategy run, with paired
bootstrap intervals (``agent.intervals``) and the worst episode.

usage: python docs/experiments/scripts/goal_table.py NAME=RESULTS_DIR [NAME=RESULTS_DIR ...]

Each RESULTS_DIR holds a ``results.json`` of ``curiosity evaluate`` (or ``--merge``) with an
``agent`` strategy beside the baselines.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from agent.intervals import PRIVILEGED, bootstrap, final_p, scene_name


def _subset(results: dict[str, Any], names: list[str]) -> dict[str, Any]:
    return dict(results, strategies={n: results["strategies"][n] for n in names})


def row(name: str, results: dict[str, Any]) -> str:
    s = results["strategies"]
    agent = s["agent"]
    others = [n for n in s if n not in PRIVILEGED]
    paper = [n for n in others if not n.startswith("ask")]
    cells = [name, f"{agent['P_T']:.3f} / {agent['sum_u']:.2f} / {agent['itb']:.3g}"]
    for group in (paper, others):
        best = max(group, key=lambda n: s[n]["itb"] if s[n]["itb"] is not None else -1)
        ci = bootstrap(_subset(results, [*group, "agent"]))["all"]["agent"].get("x_best")
        ratio = agent["itb"] / s[best]["itb"] if s[best]["itb"] else float("nan")
        lo = "n/a" if ci is None else f"{ci[0]:.2f}-{ci[1]:.2f}"
        cells.append(f"{best} {s[best]['itb']:.3g}: **{ratio:.2f}x** ({lo})")
    cells.append(f"{agent['imp_vs_random']:.1f}x" if agent.get("imp_vs_random") else "-")
    gap = bootstrap(_subset(results, ["orbit", "agent"]))["all"]["agent"]["P_T_minus_orbit"]
    cells.append(f"{s['orbit']['P_T']:.3f}: {agent['P_T'] - s['orbit']['P_T']:+.3f}")
    cells.append(f"{gap[0]:+.3f} to {gap[1]:+.3f}")
    p_agent, p_orbit = final_p(results, "agent")[1], final_p(results, "orbit")[1]
    k = int(np.argmin(p_agent))
    bad = int(np.sum((p_agent < 0.5) & (p_orbit >= 0.9)))
    cells.append(f"{p_agent[k]:.3f} (orbit {p_orbit[k]:.3f}); {bad}")
    return "| " + " | ".join(cells) + " |"


def per_scene(results: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """``results`` split by recorded scene (empty for simulated scenes or a single scene)."""
    from agent.evaluate import add_imp_vs_random, summarize

    episodes = {n: v["episodes"] for n, v in results["strategies"].items()}
    names = sorted({scene_name(e) for e in next(iter(episodes.values()))})
    if len(names) < 2:
        return {}
    t, out = int(results["config"]["budget"]), {}
    for name in names:
        strategies = {
            n: summarize([e for e in eps if scene_name(e) == name], t)
            for n, eps in episodes.items()
        }
        add_imp_vs_random(strategies)
        out[name] = dict(results, strategies=strategies)
    return out


def main(argv: list[str]) -> int:
    print(
        "| set | agent P / Σu / ITB | best but the ask rules: x (95%) | best non-learned: x (95%) "
        "| x random | orbit P: agent's less | (95%) | worst agent P_T (orbit's); P_T<0.5 at "
        "orbit>=0.9 |"
    )
    print("|" + "---|" * 8)
    for arg in argv:
        name, _, directory = arg.partition("=")
        results = json.loads((Path(directory) / "results.json").read_text())
        print(row(name, results))
        for scene, part in per_scene(results).items():
            print(row(f"{name}: {scene}", part))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
