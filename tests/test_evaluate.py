"""The evaluation harness: ITB arithmetic, episode plans, writers, a tiny real run, the CLI."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import pytest

from agent.config import EvalConfig
from agent.evaluate import add_imp_vs_random, plan_episodes, summarize
from agent.report import PLOTS, write_results
from curiosity_cli import main
from scenes.seeds import SEED_OFFSET
from tests.support.rendering import Rendered


def ep(p: list[float], u: list[int], seed: int = 0) -> dict[str, Any]:
    return {"seed": seed, "P": p, "u": u, "actions": []}


# -- ITB arithmetic on synthetic episodes -------------------------------------------------------
def test_itb_is_ratio_of_means_not_mean_of_ratios() -> None:
    # T = 3. A: P = .1 .2 .4 .6, u = 1 0 1 (sum 2); B: P = .1 .3 .3 .4, u = 1 0 0 (sum 1).
    # mean P = .1 .25 .35 .5 -> P_T = .5, P_1 = .25; mean sum u = 1.5
    # ITB (ratio of means) = (.5 - .25) / 1.5 = 1/6
    # per-episode: A (.6 - .2) / 2 = .2, B (.4 - .3) / 1 = .1 -> mean of ratios .15 (!= 1/6)
    s = summarize([ep([0.1, 0.2, 0.4, 0.6], [1, 0, 1]), ep([0.1, 0.3, 0.3, 0.4], [1, 0, 0])], 3)
    assert s["P_T"] == pytest.approx(0.5) and s["P_1"] == pytest.approx(0.25)
    assert s["P_0"] == pytest.approx(0.1) and s["sum_u"] == pytest.approx(1.5)
    assert s["itb"] == pytest.approx(1 / 6)
    assert s["itb_per_episode_mean"] == pytest.approx(0.15)
    assert s["mean_P"] == pytest.approx([0.1, 0.25, 0.35, 0.5])
    # cumulative u: A 1 1 2, B 1 1 1 -> mean 1 1 1.5
    assert s["mean_u_cum"] == pytest.approx([1.0, 1.0, 1.5])
    # ITB(1, i) = (mean P_i - mean P_1) / mean cum u_i: 0/1, .1/1, .25/1.5
    assert s["itb_curve"] == pytest.approx([0.0, 0.1, 1 / 6])
    assert s["truncated"] == 0 and s["itb_skipped"] == 0 and len(s["episodes"]) == 2


def test_episodes_that_never_ask_are_skipped_in_the_mean_of_ratios_only() -> None:
    # A as above (ratio .2) plus C: P = .1 .1 .1 .3, u = 0 0 0 (ratio undefined, skipped).
    # mean P_T = (.6 + .3) / 2 = .45, mean P_1 = (.2 + .1) / 2 = .15, mean sum u = 1
    # ITB = .3 / 1 = .3; per-episode mean over A only = .2
    s = summarize([ep([0.1, 0.2, 0.4, 0.6], [1, 0, 1]), ep([0.1, 0.1, 0.1, 0.3], [0, 0, 0])], 3)
    assert s["itb"] == pytest.approx(0.3) and s["itb_per_episode_mean"] == pytest.approx(0.2)
    assert s["itb_skipped"] == 1
    never = summarize([ep([0.1, 0.1, 0.1, 0.3], [0, 0, 0])], 3)
    assert never["itb"] is None and never["itb_per_episode_mean"] is None
    assert never["itb_curve"] == [None, None, None]


def test_truncated_episode_is_padded_with_its_last_p_and_no_asks() -> None:
    # Truncated after one timed step: P = .1 .5, u = 1 -> padded P = .1 .5 .5 .5, u = 1 0 0.
    # With A: mean P = .1 .35 .45 .55; mean sum u = (2 + 1) / 2 = 1.5
    # ITB = (.55 - .35) / 1.5 = .2 / 1.5
    s = summarize([ep([0.1, 0.2, 0.4, 0.6], [1, 0, 1]), ep([0.1, 0.5], [1])], 3)
    assert s["truncated"] == 1
    assert s["mean_P"] == pytest.approx([0.1, 0.35, 0.45, 0.55])
    assert s["mean_u_cum"] == pytest.approx([1.0, 1.0, 1.5])
    assert s["itb"] == pytest.approx(0.2 / 1.5)
    assert len(s["episodes"][1]["P"]) == 2  # the raw episode is kept as it ran
    with pytest.raises(ValueError, match="u for T=3"):
        summarize([ep([0.1, 0.2], [1, 0])], 3)  # P and u of inconsistent lengths


def test_imp_vs_random() -> None:
    # x: .2 / .02 = 10x; random itself 1x; y has no ITB -> None
    s: dict[str, dict[str, Any]] = {"random": {"itb": 0.02}, "x": {"itb": 0.2}, "y": {"itb": None}}
    add_imp_vs_random(s)
    assert s["x"]["imp_vs_random"] == pytest.approx(10.0)
    assert s["random"]["imp_vs_random"] == pytest.approx(1.0) and s["y"]["imp_vs_random"] is None
    alone: dict[str, dict[str, Any]] = {"x": {"itb": 0.2}}
    add_imp_vs_random(alone)
    assert alone["x"]["imp_vs_random"] is None


# -- plans -------------------------------------------------------------------------------------
def test_plans_are_seeded_and_follow_the_field_protocol() -> None:
    plan = plan_episodes(EvalConfig(episodes=15, seed=3))
    assert [p.scene_seed for p in plan] == [3000 + i for i in range(15)]
    assert plan == plan_episodes(EvalConfig(episodes=15, seed=3))
    assert all(0 <= p.start_view < 30 and p.scene is None for p in plan)
    assert len({p.start_view for p in plan}) > 3  # random starts, not all view 0
    last = plan_episodes(EvalConfig(episodes=1000, seed=9998))[-1]
    assert last.scene_seed is not None and last.scene_seed < SEED_OFFSET
    with pytest.raises(ValueError, match="seed"):
        EvalConfig(seed=9999)
    field = plan_episodes(EvalConfig(scenes=("a", "b"), starts=5))
    assert [(p.scene, p.start_view) for p in field[:6]] == [
        ("a", 0),
        ("a", 6),
        ("a", 12),
        ("a", 18),
        ("a", 24),
        ("b", 0),
    ]
    assert len(field) == 10 and len({p.seed for p in field}) == 10
    assert EvalConfig(budget=7).max_steps == 28


# -- a tiny real run -------------------------------------------------------------------------
T = 30


@pytest.fixture(scope="module")
def tiny() -> dict[str, Any]:
    from agent.evaluate import evaluate

    config = EvalConfig(strategies=("orbit", "jump7", "random"), episodes=2, budget=T)
    return evaluate(config, progress=False)


@pytest.mark.slow
def test_tiny_run_is_sane(tiny: dict[str, Any]) -> None:
    s = tiny["strategies"]
    assert list(s) == ["orbit", "jump7", "random"]
    # orbit asks first, then again only when the track fails (how often depends on the tracker)
    assert all(e["u"][0] == 1 and 1 <= sum(e["u"]) < T for e in s["orbit"]["episodes"])
    # jump7 asks at t = 1, 9, 17, 25: ceil(30 / 8) = 4 per episode, about T / 8
    assert [sum(e["u"]) for e in s["jump7"]["episodes"]] == [math.ceil(T / 8)] * 2
    assert s["jump7"]["sum_u"] == pytest.approx(T / 8, abs=1)
    for summary in s.values():
        assert all(0.0 <= p <= 1.0 for e in summary["episodes"] for p in e["P"])
        assert summary["truncated"] == 0 and len(summary["mean_P"]) == T + 1
        assert len(summary["mean_u_cum"]) == len(summary["itb_curve"]) == T
    seen = {n: [(e["scene_seed"], e["start_view"]) for e in v["episodes"]] for n, v in s.items()}
    assert seen["orbit"] == seen["jump7"] == seen["random"]
    assert len({e[0] for e in seen["orbit"]}) == 2
    # The same scene and trainee seed give the same untrained detector: the same P_0.
    assert s["orbit"]["P_0"] == s["jump7"]["P_0"] == s["random"]["P_0"]


@pytest.mark.slow
def test_writers_produce_schema_table_and_plots(tiny: dict[str, Any], tmp_path: Path) -> None:
    write_results(tiny, tmp_path)
    doc = json.loads((tmp_path / "results.json").read_text())
    assert set(doc) >= {"config", "strategies"} and doc["config"]["budget"] == T
    keys = {"P_T", "P_0", "P_1", "sum_u", "itb", "itb_per_episode_mean", "imp_vs_random"}
    keys |= {"mean_P", "mean_u_cum", "episodes"}
    for summary in doc["strategies"].values():
        assert keys <= set(summary)
        assert {"seed", "P", "u", "actions"} <= set(summary["episodes"][0])
    assert doc["strategies"]["random"]["imp_vs_random"] == pytest.approx(1.0)
    rows = (tmp_path / "table.md").read_text().splitlines()
    assert rows[0].startswith("| Strategy | P_30 | Σu | ITB(1,30) | Imp. vs random")
    assert [r.split("|")[1].strip() for r in rows[2:]] == ["orbit", "jump7", "random"]
    for name in PLOTS:
        data = (tmp_path / name).read_bytes()
        assert data.startswith(b"\x89PNG") and len(data) > 5000
    intervals = (tmp_path / "intervals.md").read_text()
    assert intervals.startswith("### All episodes") and "| jump7 | " in intervals


@pytest.mark.slow
def test_workers_give_the_same_results() -> None:
    from agent.evaluate import evaluate

    one = EvalConfig(strategies=("orbit", "random"), episodes=1, budget=10)
    a = evaluate(one, progress=False)["strategies"]
    b = evaluate(dataclasses.replace(one, workers=2), progress=False)["strategies"]
    assert a == b


# -- the command -----------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--strategies", "orbit,dragon"], "--strategies: unknown strategy 'dragon'"),
        (["--strategies", "agent", "--checkpoint", "missing.pt"], "missing.pt not found"),
        (["--budget", "0"], "--budget: expected a positive integer"),
        (["--episodes", "0"], "--episodes: expected a positive integer"),
        (["--n-obs", "9-3"], "--n-obs"),
        (["--n-obs", "70"], "--n-obs: n_obs must be"),
        (["--budget", "5", "--max-steps", "4"], "--max-steps: max_steps (4) must be >= budget"),
        (["--strategies", "orbit,orbit"], "--strategies: strategies repeat"),
        (["--scenes", "/nonexistent/scene"], "--scenes: /nonexistent/scene/annotations.json"),
        (["--detector", "yolo"], "--detector"),
        (["--part-offset", "0.6"], "--part-offset: part_offset must be in [0, 0.5)"),
    ],
)
def test_bad_input_exits_2_naming_the_argument(
    args: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["evaluate", *args, "--out", str(tmp_path / "o")])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_agent_strategy_with_a_malformed_checkpoint_names_the_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(SystemExit) as exc:
        main(
            [
                "evaluate",
                "--strategies",
                "agent",
                "--checkpoint",
                str(bad),
                "--out",
                str(tmp_path / "out"),
            ]
        )
    assert exc.value.code == 2 and "bad.pt" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_command_runs_recorded_scenes_from_evenly_spaced_starts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], rendered: Rendered
) -> None:
    from orbit.coco import write_space
    from scenes.world import SceneConfig

    write_space(rendered.space(SceneConfig(), 5), tmp_path / "scene")
    out = tmp_path / "out"
    argv = ["evaluate", "--strategies", "jump7", "--scenes", str(tmp_path / "scene")]
    assert main([*argv, "--starts", "2", "--budget", "3", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert printed.startswith("| Strategy") and "| jump7 |" in printed
    doc = json.loads((out / "results.json").read_text())
    episodes = doc["strategies"]["jump7"]["episodes"]
    assert [e["start_view"] for e in episodes] == [0, 15]
    assert {e["scene"] for e in episodes} == {str(tmp_path / "scene")}
    assert all(e["u"] == [1, 0, 0] for e in episodes)


def test_merged_evaluations_equal_one_run_of_all_their_strategies(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], rendered: Rendered
) -> None:
    from orbit.coco import write_space
    from scenes.world import SceneConfig

    write_space(rendered.space(SceneConfig(), 5), tmp_path / "scene")

    def run(strategies: str, out: str, budget: str = "4") -> list[str]:
        argv = ["evaluate", "--strategies", strategies, "--scenes", str(tmp_path / "scene")]
        return [*argv, "--starts", "2", "--budget", budget, "--out", str(tmp_path / out)]

    for strategies, out in (("jump7,random", "both"), ("jump7", "a"), ("random", "b")):
        assert main(run(strategies, out)) == 0
    merge = ["evaluate", "--merge", str(tmp_path / "a"), str(tmp_path / "b")]
    assert main([*merge, "--out", str(tmp_path / "merged")]) == 0
    both, merged = (
        json.loads((tmp_path / d / "results.json").read_text()) for d in ("both", "merged")
    )
    assert merged["strategies"] == both["strategies"] and merged["plan"] == both["plan"]
    assert (tmp_path / "merged" / "intervals.md").read_text() == (
        tmp_path / "both" / "intervals.md"
    ).read_text()
    capsys.readouterr()
    assert main(run("orbit", "other", budget="3")) == 0
    for dirs, message in (
        (["a", "other"], "--merge: evaluation 2 ran another plan than the first (['budget'"),
        (["a", "a"], "--merge: strategy jump7 is in more than one evaluation"),
        (["a", "missing"], "missing/results.json cannot be read"),
    ):
        with pytest.raises(SystemExit) as exc:
            main(
                [
                    "evaluate",
                    "--merge",
                    *(str(tmp_path / d) for d in dirs),
                    "--out",
                    str(tmp_path / "x"),
                ]
            )
        assert exc.value.code == 2 and message in capsys.readouterr().err


def part(name: str, **config: object) -> dict:
    """A results.json of one strategy on a one-episode plan, with these settings."""
    summary = {"itb": 0.1}
    return {"config": {"budget": 100, **config}, "plan": [1], "strategies": {name: summary}}


@pytest.mark.parametrize(
    ("name", "then", "now"),
    [
        ("props", [0, 0], [1, 3]),
        ("part_check", False, True),
        ("part_offset", 0.0, 0.1),
        ("count_stays", True, False),
    ],
)
def test_an_evaluation_made_before_a_setting_existed_still_merges(
    name: str, then: object, now: object
) -> None:
    """Baselines evaluated once are merged with agents evaluated later; a setting added in
    between takes the value the older evaluation had, and only a real difference refuses."""
    from agent.evaluate import merge_results

    old, new = part("orbit"), part("agent", **{name: then})
    assert set(merge_results([old, new])["strategies"]) == {"orbit", "agent"}
    with pytest.raises(ValueError, match=name):
        merge_results([old, part("agent", **{name: now})])


def test_a_merge_keeps_the_lap_guard_of_the_agent_s_part() -> None:
    """The guard changes only the agent: baselines merge with an agent run with or without it,
    and the merged settings say which the agent had (none for evaluations from before it)."""
    from agent.evaluate import merge_results

    def guard(results: dict) -> tuple:
        return results["config"]["lap_moves"], results["config"]["lap_confidence"]

    baselines = part("orbit", lap_moves=30, lap_confidence=0.5)
    assert guard(merge_results([baselines, part("agent", lap_moves=0)])) == (0, 0.0)
    gated = part("agent", lap_moves=12, lap_confidence=0.25)
    assert guard(merge_results([gated, baselines])) == (12, 0.25)
    assert guard(merge_results([baselines, part("agent")])) == (0, 0.0)


def test_default_strategies_are_the_baselines() -> None:
    """Options not given take EvalConfig's defaults (the paper's baselines, T = 100)."""
    from agent.cli import EVAL_FLAGS
    from agent.policies import BASELINES
    from curiosity_cli import build_parser
    from orbit.cli_args import given_values

    args = build_parser().parse_args(["evaluate", "--out", "x", "--budget", "240"])
    config = EvalConfig(**given_values(args, EVAL_FLAGS))
    assert config.strategies == BASELINES and config.budget == 240
    assert config.episodes == EvalConfig().episodes and config.max_steps == 960
