"""Bootstrap intervals: paired across strategies, stratified by scene, repeatable."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from agent.intervals import bootstrap, format_intervals, padded_curves, worst_episodes

T = 10


def episode(index: int, gain: float, asks: int, scene: str = "", p0: float = 0.2) -> dict:
    """An episode whose AP rises linearly by ``gain`` after its first step, with ``asks``."""
    p = [p0, p0] + [p0 + gain * k / (T - 1) for k in range(1, T)]
    u = [1] * asks + [0] * (T - asks)
    return {"index": index, "seed": index, "scene": scene, "start_view": 0, "P": p, "u": u}


def results(**strategies: list[dict[str, Any]]) -> dict[str, Any]:
    return {
        "config": {"budget": T},
        "strategies": {k: {"episodes": v} for k, v in strategies.items()},
    }


def test_padding_keeps_the_last_ap_and_asks_no_more() -> None:
    p, u = padded_curves([{"P": [0.1, 0.2, 0.4], "u": [1, 0]}], 4)
    assert p.tolist() == [[0.1, 0.2, 0.4, 0.4, 0.4]] and u.tolist() == [[1, 0, 0, 0]]
    with pytest.raises(ValueError, match="episode"):
        padded_curves([{"P": [0.1], "u": [1, 1]}], 4)


def test_paired_resamples_give_a_tight_ratio_where_the_agent_always_doubles_the_gain() -> None:
    rng = np.random.default_rng(0)
    gains = rng.uniform(0.1, 0.8, size=20)
    out = bootstrap(results(
        random=[episode(i, g / 4, 4) for i, g in enumerate(gains)],
        jump10=[episode(i, g, 2) for i, g in enumerate(gains)],
        agent=[episode(i, 2 * g, 2) for i, g in enumerate(gains)],
    ))["all"]  # fmt: skip
    # Each episode's gain varies a lot, but the agent's is always twice jump 10's: paired,
    # the ratio does not vary at all; the P_T intervals do.
    assert out["agent"]["x_best"] == pytest.approx([2.0, 2.0])
    assert out["jump10"]["x_random"] == pytest.approx([8.0, 8.0])
    lo, hi = out["jump10"]["P_T"]
    assert hi - lo > 0.1 and lo < np.mean(0.2 + gains) < hi


def test_recorded_scenes_get_their_own_rows_and_a_seed_repeats_them() -> None:
    eps = [episode(i, 0.1 * (1 + i % 3), 1 + i % 2, scene=f"/data/s{i % 2}/") for i in range(10)]
    data = results(orbit=eps, agent=[dict(e, u=[1] + [0] * (T - 1)) for e in eps])
    out = bootstrap(data, seed=3)
    assert set(out) == {"all", "s0", "s1"}
    assert out == bootstrap(data, seed=3)
    assert "x_random" not in out["s0"]["agent"]  # no random strategy run
    lo, hi = out["all"]["agent"]["P_T_minus_orbit"]
    assert lo == hi == pytest.approx(0.0)
    text = format_intervals(out)
    assert text.count("###") == 3 and "Scene s1" in text


def test_a_strategy_that_never_asks_has_no_itb_interval() -> None:
    out = bootstrap(results(random=[episode(i, 0.1, 0) for i in range(5)]))["all"]
    assert out["random"]["itb"] is None and "n/a" in format_intervals({"all": out})


def test_strategies_that_ran_other_episodes_are_refused() -> None:
    data = results(orbit=[episode(0, 0.1, 1, "/a/")], agent=[episode(0, 0.1, 1, "/b/")])
    with pytest.raises(ValueError, match="other episodes"):
        bootstrap(data)


def test_worst_episodes_count_falls_below_half_where_orbit_ends_high() -> None:
    # orbit gains 0.75 on every episode (P_T 0.95); the agent gains 0.75 except on episode 2,
    # where it gains nothing (P_T 0.2), and on episode 3, where it ends at 0.55.
    orbit = [episode(i, 0.75, 5) for i in range(4)]
    agent = [episode(0, 0.75, 1), episode(1, 0.75, 1), episode(2, 0.0, 1), episode(3, 0.35, 1)]
    text = worst_episodes(results(orbit=orbit, agent=agent))
    rows = {line.split(" | ")[0].strip("| "): line for line in text.splitlines()[4:]}
    assert rows["agent"] == "| agent | 0.200 | seed 2, start 0 | 0.950 | 1 of 4 |"
    assert rows["orbit"].endswith("| 0 of 4 |")
    assert worst_episodes(results(agent=agent)) == ""
