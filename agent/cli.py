"""Subcommands that join the simulator and the trainee: ``pretrain``, ``bench``, ``evaluate``,
``train``."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from sitl.cli import non_negative_int, parse_range, positive_int

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "pretrain",
        help="pretrain the trainee's base detector on procedural scenes",
        description="Render procedural scenes and pretrain the small CenterNet as a generic "
        "objectness detector: the base model (P_0) every episode starts from.",
    )
    p.add_argument(
        "--scenes", type=positive_int, default=150, help="scenes to render (30 views each)"
    )
    p.add_argument("--steps", type=positive_int, default=6000, help="gradient steps")
    p.add_argument(
        "--view-weight",
        type=float,
        default=None,
        help="weight of the cross-view consistency loss (0: off; default: PretrainConfig's)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of scenes, sampling and init")
    p.add_argument(
        "--prior-scenes",
        type=non_negative_int,
        default=600,
        help="scenes the size prior is fitted on, after the pretraining scenes (0: no prior)",
    )
    p.add_argument(
        "--size-prior-only",
        action="store_true",
        help="fit only the size prior for the weights already in --out, and add it to that file",
    )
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
    b.add_argument("--repeats", type=positive_int, default=30, help="timed repetitions")
    b.add_argument("--seed", type=int, default=0, help="scene seed")
    b.add_argument("--threads", type=positive_int, default=2, help="torch threads")
    b.set_defaults(run=run_bench, subparser=b)
    register_evaluate(sub)
    register_train(sub)
    x = sub.add_parser(
        "export",
        help="export a training checkpoint's policy (the shipped agent)",
        description="Write only the Q-network of a training checkpoint, by default to the "
        "package's agent/weights/agent.pt, which `--strategies agent` uses without --checkpoint.",
    )
    x.add_argument("--checkpoint", type=Path, required=True, help="training checkpoint.pt")
    x.add_argument("--out", type=Path, default=None, help="policy file (default: the shipped one)")
    x.add_argument(
        "--average",
        type=float,
        default=None,
        help="export the weight average of this decay (the run's --averages) instead of the "
        "network",
    )
    x.set_defaults(run=run_export, subparser=x)


def register_evaluate(sub: argparse._SubParsersAction) -> None:

    # Defaults come from here rather than EvalConfig so --help stays free of torch imports.
    baselines = "random,orbit,jump7,jump10,hist0.2,hist0.7,uncertainty,oracle"
    e = sub.add_parser(
        "evaluate",
        help="compare strategies on the same episodes (the paper's tables and plots)",
        description="Run each strategy on the same seeded episodes (simulated scenes, or "
        "recorded scene directories from evenly spaced start views) and write results.json, "
        "table.md and plots of AP, interactions and ITB per time step.",
    )
    e.add_argument("--strategies", default=baselines, help=f"comma-separated (default {baselines})")
    e.add_argument("--episodes", type=positive_int, default=15, help="simulated episodes")
    e.add_argument("--seed", type=non_negative_int, default=0, help="session seed")
    e.add_argument("--budget", type=positive_int, default=100, help="time budget T")
    e.add_argument(
        "--n-obs", type=parse_range, default=(10, 15), metavar="N|A-B", help="obstacles (10-15)"
    )
    e.add_argument("--decoys", type=non_negative_int, default=0, help="subject look-alikes")
    e.add_argument("--detector", default="fast", help="trainee detector (fast, naive, ssd300)")
    e.add_argument("--checkpoint", default=None, help="learned agent weights (strategy 'agent')")
    e.add_argument(
        "--scenes", nargs="+", type=Path, default=(), metavar="DIR", help="recorded scene dirs"
    )
    e.add_argument("--starts", type=positive_int, default=5, help="start views per scene")
    e.add_argument("--max-steps", type=positive_int, default=None, help="step cap (4 T)")
    e.add_argument("--workers", type=positive_int, default=1, help="worker processes")
    e.add_argument("--out", type=Path, required=True, help="output directory")
    e.set_defaults(run=run_evaluate, subparser=e)


def run_pretrain(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    import torch

    from agent.pretraining import PretrainDataConfig, add_size_prior, run_pretraining
    from trainee.pretrain import PretrainConfig
    from trainee.size_prior import SizePriorConfig
    from trainee.weights import BUILTIN, WeightsError

    torch.set_num_threads(2)
    view = {} if args.view_weight is None else {"view_weight": args.view_weight}
    config = PretrainDataConfig(
        scenes=args.scenes,
        pretrain=PretrainConfig(steps=args.steps, seed=args.seed, **view),
        prior_scenes=args.prior_scenes,
        size_prior=SizePriorConfig(seed=args.seed),
    )
    if args.size_prior_only:
        if not args.prior_scenes:
            parser.error("--size-prior-only needs --prior-scenes of at least 1")
        try:
            path = add_size_prior(config, args.out or BUILTIN)
        except WeightsError as exc:
            parser.error(str(exc))
    else:
        path = run_pretraining(config, args.out or BUILTIN)
    print(path)
    return 0


def run_bench(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from agent.bench import BenchConfig, bench_trainee
    from trainee.factory import DETECTORS

    names = split_names(args.detectors)
    unknown = [n for n in names if n not in DETECTORS]
    if unknown or not names:
        parser.error(f"--detectors: unknown {unknown or 'none given'}; choose from {DETECTORS}")
    result = bench_trainee(
        BenchConfig(detectors=names, repeats=args.repeats, seed=args.seed, threads=args.threads)
    )
    print(json.dumps(result, indent=2))
    return 0


def run_evaluate(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from agent.behaviour import write_behaviour
    from agent.coco import RecordingError
    from agent.evaluate import EvalConfig, check_scenes, check_strategies, evaluate
    from agent.report import format_table, write_results
    from trainee.factory import DETECTORS

    strategies = split_names(args.strategies)
    if not strategies:
        parser.error("--strategies: none given")
    if args.detector not in DETECTORS:
        parser.error(f"--detector: unknown {args.detector!r}; choose from {DETECTORS}")
    if args.out.exists() and not args.out.is_dir():
        parser.error(f"--out {args.out} exists and is not a directory")
    try:
        check_strategies(strategies, args.checkpoint)
    except ValueError as exc:
        parser.error(f"--strategies: {exc}")
    try:
        config = EvalConfig(
            strategies=strategies,
            episodes=args.episodes,
            seed=args.seed,
            budget=args.budget,
            n_obs=args.n_obs,
            decoys=args.decoys,
            detector=args.detector,
            checkpoint=args.checkpoint,
            workers=args.workers,
            scenes=tuple(str(d) for d in args.scenes),
            starts=args.starts,
            max_steps=args.max_steps,
        )
        env_config = config.env_config()
    except ValueError as exc:
        # Config messages start with the field at fault ("n_obs must be ..."): name the option.
        option = "--" + str(exc).split(" ", 1)[0].replace("_", "-")
        parser.error(f"{option}: {exc}")
    if args.starts > env_config.orbit.n_views:
        parser.error(f"--starts: at most {env_config.orbit.n_views} (views), got {args.starts}")
    try:
        check_scenes(config.scenes, env_config.orbit.n_views, env_config.scene.image_size)
    except RecordingError as exc:
        parser.error(f"--scenes: {exc}")
    results = evaluate(config)
    paths = write_results(results, args.out)
    paths.append(write_behaviour(results, args.out))
    log.info("results in %s (%s)", args.out, ", ".join(p.name for p in paths))
    print(format_table(results), end="")
    print(paths[-1].read_text(), end="")
    return 0


# ``curiosity train`` options: (flag, TrainConfig field, type, default shown in --help, help).
# Defaults are written out so that --help needs no torch import; tests/test_dqn.py checks them
# against TrainConfig. Options are None unless given, so that a resumed run keeps its stored
# configuration and changes only what is given again.
GUIDES = ("ask2stay50gap10", "ask3stay30gap5")
TRAIN_OPTIONS: tuple[tuple[str, str, str, object, str], ...] = (
    ("--episodes", "episodes", "positive", 2000, "training episodes in all"),
    ("--seed", "seed", "non_negative", 0, "run seed (init, exploration, scenes)"),
    ("--n-envs", "n_envs", "positive", 4, "environments stepped together"),
    ("--budget", "budget", "positive", 100, "time budget T per episode"),
    ("--w-p", "w_p", "float", 0.8, "learning-reward weight w_p"),
    ("--lr", "lr", "float", 1e-4, "Adam learning rate"),
    ("--stored-state", "stored_state", "bool", True, "replay the acting LSTM state (R2D2)"),
    ("--time-input", "time_input", "bool", True, "the network reads the budget share spent"),
    ("--coverage-input", "coverage_input", "bool", False, "it reads the label coverage too"),
    ("--batch", "batch", "positive", 16, "sequences per update"),
    ("--seq-len", "seq_len", "positive", 16, "steps per sequence (first half: burn-in)"),
    ("--replay-steps", "replay_steps", "positive", 30_000, "replay capacity (35 KB a step)"),
    ("--learning-starts", "learning_starts", "non_negative", 2000, "transitions before updates"),
    ("--train-every", "train_every", "positive", 32, "env steps per gradient update"),
    ("--target-update-every", "target_update_every", "positive", 500, "updates per target copy"),
    ("--epsilon-start", "epsilon_start", "float", 1.0, "exploration rate at the first episode"),
    ("--epsilon-end", "epsilon_end", "float", 0.1, "exploration rate after the decay"),
    ("--epsilon-fraction", "epsilon_fraction", "float", 0.4, "episodes fraction of eps decay"),
    ("--guides", "guides", "names", GUIDES, "rules that play guided episodes (comma list)"),
    ("--guide-fraction", "guide_fraction", "float", 0.25, "share of episodes guides play"),
    ("--demo-weight", "demo_weight", "float", 0.0, "DQfD margin-loss weight on guided steps"),
    ("--demo-margin", "demo_margin", "float", 0.8, "DQfD margin of the guide's action"),
    ("--init-from", "init_from", "str", None, "start from this checkpoint's network"),
    ("--curriculum", "curriculum", "range", (10, 20), "obstacles at first and last episode"),
    ("--decoys", "decoys", "range", (0, 0), "decoys per training scene (drawn per episode)"),
    ("--eval-every", "eval_every", "non_negative", 100, "episodes between evaluations (0: off)"),
    ("--eval-episodes", "eval_episodes", "positive", 5, "held-out episodes per evaluation"),
    ("--averages", "averages", "floats", (0.998,), "decays of weight averages kept (comma list)"),
    ("--snapshot-every", "snapshot_every", "non_negative", 0, "episodes between snapshots"),
    ("--checkpoint-every", "checkpoint_every", "positive", 50, "episodes between checkpoints"),
    ("--threads", "threads", "positive", 2, "torch threads"),
    ("--detector", "detector", "str", "fast", "trainee detector (fast, naive, ssd300)"),
    ("--fixed-scene", "fixed_scene", "non_negative", None, "train on this one scene seed"),
)


def split_names(text: str) -> tuple[str, ...]:
    """The names of a comma-separated list, blanks dropped (possibly none)."""
    return tuple(n.strip() for n in text.split(",") if n.strip())


def parse_names(text: str) -> tuple[str, ...]:
    """argparse type: a comma-separated list of at least one name, e.g. ``ask2stay20gap10``."""
    names = split_names(text)
    if not names:
        raise argparse.ArgumentTypeError(f"expected comma-separated names, got {text!r}")
    return names


def parse_floats(text: str) -> tuple[float, ...]:
    """argparse type: a comma-separated list of numbers, possibly empty (``--averages ''``)."""
    try:
        return tuple(float(n) for n in split_names(text))
    except ValueError:
        message = f"expected comma-separated numbers, got {text!r}"
        raise argparse.ArgumentTypeError(message) from None


def parse_bool(text: str) -> bool:
    """argparse type: yes/no, true/false, on/off or 1/0."""
    value = {"yes": True, "true": True, "on": True, "1": True,
             "no": False, "false": False, "off": False, "0": False}.get(text.lower())  # fmt: skip
    if value is None:
        raise argparse.ArgumentTypeError(f"expected yes or no, got {text!r}")
    return value


def register_train(sub: argparse._SubParsersAction) -> None:
    types = {"positive": positive_int, "non_negative": non_negative_int, "float": float,
             "range": parse_range, "str": str, "names": parse_names,
             "bool": parse_bool, "floats": parse_floats}  # fmt: skip
    t = sub.add_parser(
        "train",
        help="train the curiosity agent (recurrent double dueling DQN)",
        description="Train the curiosity agent on procedural scenes with a curriculum of "
        "obstacles; writes train.csv, eval.csv, train.rrd (Rerun), checkpoint.pt and "
        "replay.npz to --out. Ctrl-C stops with a checkpoint; --resume continues exactly, "
        "with the stored configuration unless options are given again.",
    )
    t.add_argument("--out", type=Path, required=True, help="output directory")
    t.add_argument("--resume", action="store_true", help="continue the run in --out")
    for flag, _field, kind, default, text in TRAIN_OPTIONS:
        sep = "," if kind in ("names", "floats") else "-"
        shown = sep.join(map(str, default)) if isinstance(default, tuple) else default
        shown = "none" if shown in ("", None) else shown
        t.add_argument(flag, type=types[kind], default=None, help=f"{text} (default {shown})")
    t.add_argument("--no-rerun", action="store_true", help="do not write train.rrd")
    t.add_argument(
        "--stop-after",
        type=positive_int,
        default=None,
        help="stop with a checkpoint once this many episodes are done, as if interrupted "
        "(the schedules still follow --episodes); --resume continues",
    )
    t.set_defaults(run=run_train, subparser=t)


def run_train(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from dataclasses import fields

    from agent.checkpoint import TRAINING_KEYS, CheckpointError, load_checkpoint
    from agent.train import TrainConfig, train
    from agent.training_support import ADDED_FIELDS

    given = {f: getattr(args, f) for _, f, *_ in TRAIN_OPTIONS if getattr(args, f) is not None}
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
        field = str(exc).split(" ", 1)[0]
        flag = next((o[0] for o in TRAIN_OPTIONS if o[1] == field), "options")
        parser.error(f"{flag}: {exc}")
    try:
        path = train(config, args.out, resume=args.resume, stop_after=args.stop_after)
    except CheckpointError as exc:  # without --resume only --init-from reads a checkpoint
        parser.error(f"{'--resume' if args.resume else '--init-from'}: {exc}")
    print(path)
    return 0


def run_export(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from agent.checkpoint import CheckpointError, export_policy
    from agent.policies import DEFAULT_AGENT

    try:
        print(export_policy(args.checkpoint, args.out or DEFAULT_AGENT, args.average))
    except CheckpointError as exc:
        parser.error(f"--checkpoint: {exc}")
    return 0
