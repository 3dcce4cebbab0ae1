"""Subcommands that join the simulator and the trainee: ``pretrain`` and ``bench``."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

log = logging.getLogger(__name__)


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "pretrain",
        help="pretrain the trainee's base detector on procedural scenes",
        description="Render procedural scenes and pretrain the small CenterNet as a generic "
        "objectness detector: the base model (P_0) every episode starts from.",
    )
    p.add_argument(
        "--scenes", type=_positive_int, default=60, help="scenes to render (30 views each)"
    )
    p.add_argument("--steps", type=_positive_int, default=3000, help="gradient steps")
    p.add_argument("--seed", type=int, default=0, help="seed of scenes, sampling and init")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="weights file (default: the package's built-in trainee/weights/centernet.pt)",
    )
    p.set_defaults(run=run_pretrain, subparser=p)

    b = sub.add_parser(
        "bench",
        help="benchmark a component and print JSON",
        description="Benchmark a component; prints medians as JSON on stdout.",
    )
    b.add_argument("component", choices=["trainee"], help="what to benchmark")
    b.add_argument(
        "--detectors",
        default="fast,naive,ssd300",
        help="comma-separated detectors (fast, naive, ssd300)",
    )
    b.add_argument("--repeats", type=_positive_int, default=30, help="timed repetitions")
    b.add_argument("--seed", type=int, default=0, help="scene seed")
    b.add_argument("--threads", type=_positive_int, default=2, help="torch threads")
    b.set_defaults(run=run_bench, subparser=b)


def run_pretrain(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    import torch

    from agent.pretraining import PretrainDataConfig, run_pretraining
    from trainee.pretrain import PretrainConfig
    from trainee.weights import BUILTIN

    torch.set_num_threads(2)
    config = PretrainDataConfig(
        scenes=args.scenes, pretrain=PretrainConfig(steps=args.steps, seed=args.seed)
    )
    path = run_pretraining(config, args.out or BUILTIN)
    print(path)
    return 0


def run_bench(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from agent.bench import BenchConfig, bench_trainee
    from trainee.factory import DETECTORS

    names = tuple(n.strip() for n in args.detectors.split(",") if n.strip())
    unknown = [n for n in names if n not in DETECTORS]
    if unknown or not names:
        parser.error(f"--detectors: unknown {unknown or 'none given'}; choose from {DETECTORS}")
    result = bench_trainee(
        BenchConfig(detectors=names, repeats=args.repeats, seed=args.seed, threads=args.threads)
    )
    print(json.dumps(result, indent=2))
    return 0
