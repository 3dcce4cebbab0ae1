"""``curiosity sweep``: training runs over seeds and settings, on Ray or one after another.

Its training flags are ``curiosity train``'s (:data:`agent.cli.TRAIN_FLAGS`, the base of every
run); ``--seeds`` and ``--set FIELD=VALUE`` (repeated: each adds a value to that field's
axis) make the grid. Like every command module it imports no torch until it runs.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any

from agent.cli import (
    TRAIN_FLAGS,
    TRAIN_TYPES,
    add_cluster_arguments,
    cluster_failed,
    cluster_from,
)
from agent.config import ClusterError, TrainConfig
from orbit.cli_args import TYPES, add_config_flags, config_error, given_values, parse_ints

SWEEP_BASE_FLAGS = tuple(name for name in TRAIN_FLAGS if name != "seed")


def add_sweep_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Train one run per seed and setting into --out/NAME (as Ray tasks with --ray, else one "
        "after another), resuming runs that have a checkpoint, and write summary.csv and "
        "summary.md with each run's last evaluation on the held-out scenes."
    )
    p.add_argument("--out", type=Path, required=True, help="sweep directory")
    p.add_argument("--seeds", type=parse_ints, default=(0, 1, 2), help="run seeds (default 0,1,2)")
    p.add_argument(
        "--set",
        dest="grid",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="a value of a training setting (a train flag's name, e.g. lr=3e-4); repeat to "
        "add values to its axis and to add axes",
    )
    add_config_flags(p, TrainConfig, SWEEP_BASE_FLAGS, TRAIN_TYPES)
    p.add_argument("--no-rerun", action="store_true", help="do not write the runs' train.rrd")
    add_cluster_arguments(p, ("actors",))


def _grid(
    texts: list[str], parser: argparse.ArgumentParser
) -> tuple[tuple[str, tuple[Any, ...]], ...]:
    """``--set`` values as (field, values) axes, each value parsed as its train flag is."""
    fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    kinds = {n: TRAIN_TYPES.get(n) or TYPES[str(fields[n].type)] for n in SWEEP_BASE_FLAGS}
    axes: dict[str, list[Any]] = {}
    for text in texts:
        name, sep, value = text.partition("=")
        name = name.strip().replace("-", "_")
        if not sep or name not in kinds:
            parser.error(f"--set: expected FIELD=VALUE with a train flag's name, got {text!r}")
        try:
            parsed = kinds[name](value)
        except (argparse.ArgumentTypeError, ValueError) as exc:
            parser.error(f"--set {name}: {exc}")
        axes.setdefault(name, []).append(parsed)
    return tuple((name, tuple(values)) for name, values in axes.items())


def run_sweep(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from agent.sweep import SweepConfig, plan_runs, sweep

    cluster = cluster_from(args, parser, ("actors",))
    if args.out.exists() and not args.out.is_dir():
        parser.error(f"--out {args.out} exists and is not a directory")
    try:
        rerun = {"rerun": False} if args.no_rerun else {}
        base = TrainConfig(**given_values(args, SWEEP_BASE_FLAGS), **rerun)
    except ValueError as exc:
        config_error(parser, exc, SWEEP_BASE_FLAGS)
    try:
        config = SweepConfig(seeds=tuple(args.seeds), grid=_grid(args.grid, parser))
        plan_runs(base, config)  # every run's configuration is valid before any trains
    except ValueError as exc:
        parser.error(f"--set: {exc}")
    try:
        rows = sweep(base, config, args.out, cluster)
    except ClusterError as exc:
        return cluster_failed(exc)
    print((args.out / "summary.md").read_text(), end="")
    return 0 if rows else 1
