"""Writing evaluation results: JSON, the paper's table in markdown, and its three plots.

Kept apart from the harness so that a results.json from any run (or machine) can be re-rendered
without running an episode, and so that matplotlib loads only when something is drawn.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

from agent.intervals import bootstrap, format_intervals, worst_episodes
from orbit.durable import write_json_atomic

log = logging.getLogger(__name__)

PLOTS = ("ap.png", "interactions.png", "itb.png")


def sig3(value: float | None) -> str:
    """Three significant digits, as the paper's tables print; "n/a" for undefined values."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    return f"{value:.3g}"


def format_table(results: dict[str, Any]) -> str:
    """The paper's table (Strategy | P_T | sum u | ITB(1,T) | Imp. vs random), one row per
    strategy, with P_0 and the per-episode mean ITB added so the two averages can be compared."""
    t = int(results["config"]["budget"])
    header = [
        "Strategy",
        f"P_{t}",
        "Σu",
        f"ITB(1,{t})",
        "Imp. vs random",
        "P_0",
        "ITB per-episode mean",
    ]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name, s in results["strategies"].items():
        imp = s.get("imp_vs_random")
        row = [
            name,
            sig3(s["P_T"]),
            sig3(s["sum_u"]),
            sig3(s["itb"]),
            "n/a" if imp is None else f"{sig3(imp)}x",
            sig3(s["P_0"]),
            sig3(s["itb_per_episode_mean"]),
        ]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def _plot(results: dict[str, Any], key: str, start: int, ylabel: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name, s in results["strategies"].items():
        ys = [math.nan if y is None else y for y in s[key]]
        ax.plot(range(start, start + len(ys)), ys, label=name)
    ax.set_xlabel("time step i")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_plots(results: dict[str, Any], out_dir: Path) -> list[Path]:
    """ap.png (mean P_i), interactions.png (mean cumulative u), itb.png (ITB(1, i))."""
    out_dir = Path(out_dir)
    specs = [
        ("mean_P", 0, "mean AP P_i"),
        ("mean_u_cum", 1, "mean interactions Σ u_1..u_i"),
        ("itb_curve", 1, "ITB(1, i) of the mean curves"),
    ]
    paths = []
    for name, (key, start, ylabel) in zip(PLOTS, specs, strict=True):
        path = out_dir / name
        _plot(results, key, start, ylabel, path)
        paths.append(path)
    return paths


def write_results(results: dict[str, Any], out_dir: Path) -> list[Path]:
    """results.json, table.md, intervals.md (``agent.intervals``) and the plots under
    ``out_dir``; returns the paths written."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path = out_dir / "results.json"
    write_json_atomic(json_path, results, indent=1, allow_nan=False)
    table_path = out_dir / "table.md"
    table_path.write_text(format_table(results))
    intervals_path = out_dir / "intervals.md"
    intervals_path.write_text(format_intervals(bootstrap(results)) + "\n" + worst_episodes(results))
    paths = [json_path, table_path, intervals_path, *write_plots(results, out_dir)]
    log.info("wrote %s", ", ".join(str(p) for p in paths))
    return paths
