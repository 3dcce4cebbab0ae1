"""How much AP a base model lets each strategy reach: a quick probe of trainee settings.

    python scripts/probe_trainee.py --weights builtin old.pt --episodes 30 --seed 500 \
        --strategies ask1stay99gap0,ask2stay50gap10,jump10,orbit [--set replay_per_round=2]

Runs the strategies on the same episodes (the evaluation harness's plan for ``--seed``) with
the fast trainee built from each weights file, and prints one line per pair: P_0, P_T, sum u
and ITB, averaged as ``curiosity evaluate`` averages them. Rules and baselines only need the
observation, so this compares base models (and, with ``--set``, online-training settings)
without training an agent on each. Pretraining
variants come from ``curiosity pretrain --out FILE``; the weights shipped before the
consistency loss are ``git show 58fd252:trainee/weights/centernet.pt``.
"""

from __future__ import annotations

import argparse
import time

import torch

from agent.cli import split_names
from agent.env import OrbitEnv
from agent.evaluate import EvalConfig, plan_episodes, run_episode, summarize
from agent.policies import make_policy
from trainee.fast import CenterNetConfig, CenterNetDetector


def parse_overrides(items: list[str]) -> dict[str, object]:
    """``FIELD=VALUE`` strings -> CenterNetConfig keyword arguments, typed like the defaults."""
    defaults = CenterNetConfig()
    out: dict[str, object] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not hasattr(defaults, name):
            raise SystemExit(f"--set {item!r}: expected FIELD=VALUE with a CenterNetConfig field")
        kind = type(getattr(defaults, name))
        what = f"--set {item!r}: {name} is of type {kind.__name__}"
        if kind not in (int, float, str):
            raise SystemExit(f"{what}, not settable here")
        try:
            out[name] = kind(value)
        except ValueError:
            raise SystemExit(f"{what}, and {value!r} is not one") from None
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--weights", nargs="+", default=["builtin"], help="files, or builtin")
    parser.add_argument("--strategies", default="ask1stay99gap0,ask2stay50gap10,jump10,orbit")
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--seed", type=int, default=500)
    parser.add_argument("--budget", type=int, default=100)
    parser.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="FIELD=VALUE",
        help="CenterNetConfig fields to override, e.g. replay_keep=per_view replay_size=30",
    )
    args = parser.parse_args()
    overrides = parse_overrides(args.set)
    torch.set_num_threads(1)
    config = EvalConfig(seed=args.seed, episodes=args.episodes, budget=args.budget)
    plan = plan_episodes(config)
    for weights in args.weights:
        detector = CenterNetDetector(CenterNetConfig(weights=weights, **overrides))
        env = OrbitEnv(config.env_config(), detector=detector)
        for strategy in split_names(args.strategies):
            start = time.perf_counter()
            episodes = [
                run_episode(strategy, env, make_policy(strategy, env), item) for item in plan
            ]
            s = summarize(episodes, args.budget)
            print(
                f"{weights} {' '.join(args.set)}  {strategy:16s}  "
                f"P_0 {s['P_0']:.3f}  P_T {s['P_T']:.3f}  sum_u {s['sum_u']:.2f}  "
                f"ITB {s['itb']:.4f}  ({time.perf_counter() - start:.0f} s)",
                flush=True,
            )


if __name__ == "__main__":
    main()
