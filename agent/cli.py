"""Commands of the agent: ``curiosity evaluate`` (compare strategies on the same episodes),
``curiosity train`` (the curiosity agent) and ``curiosity export`` (the shipped policy).

Their flags are generated from :class:`agent.config.EvalConfig` and
:class:`agent.config.TrainConfig` (:mod:`orbit.cli_args`), the single source of every default.
Heavy imports (torch, the renderer) stay inside the ``run_*`` functions.
"""

from __future__ import annotations

import argparse
import importlib.util
import logging
from pathlib import Path

from agent.config import ClusterConfig, ClusterError, EvalConfig, TrainConfig
from orbit.cli_args import (
    add_config_flags,
    config_error,
    flag_of,
    given_values,
    non_negative_int,
    positive_int,
)

log = logging.getLogger(__name__)

CLUSTER_FLAGS = {"address": "--ray"}
"""ClusterConfig's address is given as --ray; its other fields by their own names."""


def add_cluster_arguments(p: argparse.ArgumentParser, names: tuple[str, ...]) -> None:
    """``--ray ADDRESS`` and the named ClusterConfig fields (the ``ray`` extra)."""
    group = p.add_argument_group("Ray (pip install -e .[ray])")
    add_config_flags(group, ClusterConfig, ("address", *names), {"actors": positive_int,
                     "jobs_per_actor": positive_int, "weights_every": positive_int},
                     CLUSTER_FLAGS)  # fmt: skip


def cluster_failed(exc: ClusterError) -> int:
    """Report a cluster's failure in one line; the exit status of a run it ended (what the
    run had written, its checkpoint included, is kept)."""
    log.error("%s", exc)
    return 1


def cluster_from(
    args: argparse.Namespace, parser: argparse.ArgumentParser, names: tuple[str, ...]
) -> ClusterConfig | None:
    """The ClusterConfig of the Ray flags given, or None without ``--ray`` (a local run); an
    argument error where Ray is not installed or a Ray flag comes without ``--ray``."""
    given = given_values(args, ("address", *names))
    if "address" not in given:
        if given:
            parser.error(f"{', '.join(flag_of(n) for n in given)}: only with --ray")
        return None
    if importlib.util.find_spec("ray") is None:
        parser.error("--ray: Ray is not installed (pip install -e .[ray])")
    try:
        return ClusterConfig(**given)
    except ValueError as exc:
        config_error(parser, exc, ("address", *names), CLUSTER_FLAGS)


EVAL_FLAGS = (
    "strategies",
    "episodes",
    "seed",
    "budget",
    "n_obs",
    "decoys",
    "props",
    "style",
    "texture_dir",
    "detector",
    "checkpoint",
    "lap_moves",
    "lap_confidence",
    "part_check",
    "part_offset",
    "count_stays",
    "starts",
    "max_steps",
    "workers",
)
EVAL_TYPES = {
    "episodes": positive_int,
    "seed": non_negative_int,
    "budget": positive_int,
    "decoys": non_negative_int,
    "starts": positive_int,
    "max_steps": positive_int,
    "workers": positive_int,
    "lap_moves": non_negative_int,
}


def add_evaluate_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Run each strategy on the same seeded episodes (simulated scenes, or recorded scene "
        "directories from evenly spaced start views) and write results.json, table.md and "
        "plots of AP, interactions and ITB per time step."
    )
    add_config_flags(p, EvalConfig, EVAL_FLAGS, EVAL_TYPES)
    p.add_argument(
        "--scenes", nargs="+", type=Path, default=(), metavar="DIR", help="recorded scene dirs"
    )
    p.add_argument(
        "--merge",
        nargs="+",
        type=Path,
        default=(),
        metavar="DIR",
        help="write one evaluation from these earlier ones of the same plan (other strategies; "
        "their settings are used and the other flags ignored) instead of running episodes",
    )
    p.add_argument("--out", type=Path, required=True, help="output directory")
    add_cluster_arguments(p, ("actors",))


def _merge_evaluations(args: argparse.Namespace, parser: argparse.ArgumentParser) -> dict:
    import json

    from agent.evaluate import merge_results

    parts = []
    for directory in args.merge:
        path = directory / "results.json"
        try:
            part = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            parser.error(f"--merge: {path} cannot be read ({exc})")
        if not isinstance(part, dict) or not {"config", "strategies"} <= part.keys():
            parser.error(f"--merge: {path} is not an evaluation's results.json")
        parts.append(part)
    try:
        return merge_results(parts)
    except ValueError as exc:
        parser.error(f"--merge: {exc}")


def run_evaluate(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from agent.evaluate import check_scenes, check_strategies, evaluate
    from orbit.coco import RecordingError
    from trainee.factory import DETECTORS

    if args.out.exists() and not args.out.is_dir():
        parser.error(f"--out {args.out} exists and is not a directory")
    cluster = cluster_from(args, parser, ("actors",))
    if args.merge:
        results = _merge_evaluations(args, parser)
        return _report(results, args.out)
    try:
        scenes = tuple(str(d) for d in args.scenes)
        config = EvalConfig(**given_values(args, EVAL_FLAGS), scenes=scenes)
        env_config = config.env_config()
    except ValueError as exc:
        config_error(parser, exc, EVAL_FLAGS)
    if config.detector not in DETECTORS:
        parser.error(f"--detector: unknown {config.detector!r}; choose from {DETECTORS}")
    try:
        check_strategies(config.strategies, config.checkpoint)
    except ValueError as exc:
        parser.error(f"--strategies: {exc}")
    if config.starts > env_config.orbit.n_views:
        parser.error(f"--starts: at most {env_config.orbit.n_views} (views), got {config.starts}")
    try:
        check_scenes(config.scenes, env_config.orbit.n_views, env_config.scene.image_size)
    except RecordingError as exc:
        parser.error(f"--scenes: {exc}")
    try:
        results = evaluate(config, cluster=cluster)
    except ClusterError as exc:
        return cluster_failed(exc)
    return _report(results, args.out)


def _report(results: dict, out: Path) -> int:
    from agent.behaviour import write_behaviour
    from agent.report import format_table, write_results

    paths = write_results(results, out)
    paths.append(write_behaviour(results, out))
    log.info("results in %s (%s)", out, ", ".join(p.name for p in paths))
    print(format_table(results), end="")
    print(paths[-1].read_text(), end="")
    return 0


TRAIN_FLAGS = (
    "episodes",
    "seed",
    "n_envs",
    "budget",
    "w_p",
    "return_cost",
    "lr",
    "stored_state",
    "time_input",
    "coverage_input",
    "trainee_input",
    "asked_input",
    "budgets",
    "batch",
    "seq_len",
    "replay_steps",
    "learning_starts",
    "train_every",
    "target_update_every",
    "epsilon_start",
    "epsilon_end",
    "epsilon_fraction",
    "guides",
    "guide_fraction",
    "demo_weight",
    "demo_margin",
    "init_from",
    "curriculum",
    "decoys",
    "props",
    "style",
    "texture_dir",
    "eval_every",
    "eval_episodes",
    "averages",
    "snapshot_every",
    "checkpoint_every",
    "threads",
    "detector",
    "part_check",
    "part_offset",
    "count_stays",
    "fixed_scene",
)
"""The TrainConfig fields ``curiosity train`` takes as flags. A flag not given keeps the stored
configuration on ``--resume`` (and the default otherwise)."""
TRAIN_TYPES = {
    name: positive_int
    for name in ("episodes", "n_envs", "budget", "batch", "seq_len", "replay_steps",
                 "train_every", "target_update_every", "eval_episodes", "checkpoint_every",
                 "threads")
} | {
    name: non_negative_int
    for name in ("seed", "learning_starts", "eval_every", "snapshot_every", "fixed_scene")
}  # fmt: skip


def add_train_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Train the curiosity agent on procedural scenes with a curriculum of obstacles; writes "
        "train.csv, eval.csv, train.rrd (Rerun), checkpoint.pt and replay.npz to --out. "
        "Ctrl-C stops with a checkpoint; --resume continues exactly, with the stored "
        "configuration unless options are given again."
    )
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    add_config_flags(p, TrainConfig, TRAIN_FLAGS, TRAIN_TYPES)
    p.add_argument("--no-rerun", action="store_true", help="do not write train.rrd")
    p.add_argument(
        "--stop-after",
        type=positive_int,
        default=None,
        help="stop with a checkpoint once this many episodes are done, as if interrupted "
        "(the schedules still follow --episodes); --resume continues",
    )
    add_cluster_arguments(p, TRAIN_CLUSTER_FLAGS)


TRAIN_CLUSTER_FLAGS = ("actors", "jobs_per_actor", "weights_every")


def run_train(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from dataclasses import fields

    from agent.checkpoint import TRAINING_KEYS, CheckpointError, load_checkpoint
    from agent.train import train
    from agent.training_support import ADDED_FIELDS

    given = given_values(args, TRAIN_FLAGS)
    cluster = cluster_from(args, parser, TRAIN_CLUSTER_FLAGS)
    if args.no_rerun:
        given["rerun"] = False
    ckpt = args.out / "checkpoint.pt"
    if args.out.exists() and not args.out.is_dir():
        parser.error(f"--out {args.out} exists and is not a directory")
    stored: dict = {}
    if args.resume:
        try:
            stored = {**ADDED_FIELDS, **load_checkpoint(ckpt, require=TRAINING_KEYS)["config"]}
        except CheckpointError as exc:
            parser.error(f"--resume: {exc}")
        known = {f.name for f in fields(TrainConfig)}
        stored = {k: tuple(v) if isinstance(v, list) else v for k, v in stored.items()
                  if k in known}  # fmt: skip
    elif ckpt.exists():
        parser.error(f"--out {args.out} holds a run: pass --resume, or choose another directory")
    try:
        config = TrainConfig(**{**stored, **given})
    except ValueError as exc:
        config_error(parser, exc, TRAIN_FLAGS)
    try:
        if cluster is None:
            path = train(config, args.out, resume=args.resume, stop_after=args.stop_after)
        else:
            from agent.distributed import train_distributed

            path = train_distributed(
                config, cluster, args.out, resume=args.resume, stop_after=args.stop_after
            )
    except ClusterError as exc:
        return cluster_failed(exc)
    except CheckpointError as exc:  # without --resume only --init-from reads a checkpoint
        parser.error(f"{'--resume' if args.resume else '--init-from'}: {exc}")
    print(path)
    return 0


def add_export_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Write only the Q-network of a training checkpoint, by default to the package's "
        "agent/weights/agent.pt, which `--strategies agent` uses without --checkpoint."
    )
    p.add_argument("--checkpoint", type=Path, required=True, help="training checkpoint.pt")
    p.add_argument("--out", type=Path, default=None, help="policy file (default: the shipped one)")
    p.add_argument(
        "--average",
        type=float,
        default=None,
        help="export the weight average of this decay (the run's --averages) instead of the "
        "network",
    )


def run_export(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from agent.checkpoint import CheckpointError, export_policy
    from agent.policies import DEFAULT_AGENT

    try:
        print(export_policy(args.checkpoint, args.out or DEFAULT_AGENT, args.average))
    except CheckpointError as exc:
        parser.error(f"--checkpoint: {exc}")
    return 0
