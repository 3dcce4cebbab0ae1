"""Commands of the world generator: ``curiosity scene`` (render one scene), ``curiosity
pretrain`` (the trainee's base model from rendered scenes) and ``curiosity bench`` (what a
training step costs the trainee). Heavy imports stay inside the ``run_*`` functions."""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

from orbit.cli_args import (
    add_config_flags,
    config_error,
    given_values,
    non_negative_int,
    parse_names,
    parse_range,
    positive_int,
)
from scenes.bench import BenchConfig
from scenes.style import STYLES
from scenes.world import SUBJECT_KINDS

log = logging.getLogger(__name__)


def add_scene_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Render the 30 orbit views of a procedural scene, with the subject's ground-truth "
        "boxes, as COCO annotations, images and a montage."
    )
    p.add_argument("--seed", type=non_negative_int, required=True, help="scene seed")
    p.add_argument(
        "--n-obs",
        type=parse_range,
        default=(10, 15),
        metavar="N|A-B",
        help="number of obstacles, or an inclusive range to draw from (default 10-15)",
    )
    p.add_argument(
        "--subject",
        choices=SUBJECT_KINDS,
        default=None,
        help="subject kind (default: drawn from the paper's six)",
    )
    p.add_argument(
        "--decoys",
        type=non_negative_int,
        default=0,
        help="objects of the subject's kind in other colours",
    )
    p.add_argument("--size", type=non_negative_int, default=128, help="view side in pixels")
    add_look_arguments(p, "flat colours (the paper's) or varied textures, light, camera and noise")
    p.add_argument("--out", type=Path, required=True, help="output directory")


def add_look_arguments(p: argparse.ArgumentParser, style_help: str) -> None:
    """--style, --texture-dir and --props: SceneConfig's look of the world, for ``curiosity
    scene`` and ``curiosity sitl``."""
    p.add_argument("--style", choices=STYLES, default="flat", help=style_help)
    p.add_argument(
        "--texture-dir",
        default=None,
        metavar="DIR",
        help="with --style varied: photographs to cut textures from",
    )
    p.add_argument(
        "--props",
        type=parse_range,
        default=(0, 0),
        metavar="N|A-B",
        help="pybullet's textured models (duck, teddy, r2d2, ...) placed among the obstacles",
    )


def run_scene(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from orbit.coco import write_space
    from orbit.montage import write_montage
    from scenes.scene import render_space
    from scenes.world import SceneConfig

    try:
        config = SceneConfig(
            subject=args.subject,
            n_obs=args.n_obs,
            decoys=args.decoys,
            props=args.props,
            image_size=args.size,
            style=args.style,
            texture_dir=args.texture_dir,
        )
    except ValueError as exc:
        parser.error(str(exc))
    if args.out.exists() and not args.out.is_dir():
        parser.error(f"--out {args.out} exists and is not a directory")
    start = time.perf_counter()
    space = render_space(config, args.seed)
    elapsed = time.perf_counter() - start
    path = write_space(space, args.out)
    write_montage(space, args.out / "montage.png")
    log.info(
        "scene %d (%s, %d obstacles): %d views in %.2f s, %d with a visible subject",
        args.seed,
        space.metadata["subject"],
        space.metadata["n_obs"],
        space.n_views,
        elapsed,
        int(space.has_subject.sum()),
    )
    print(path)
    return 0


def add_pretrain_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Render procedural scenes and pretrain the small CenterNet as a generic objectness "
        "detector: the base model (P_0) every episode starts from. Defaults are the configs' "
        "(scenes.pretraining.PretrainDataConfig, trainee.pretrain.PretrainConfig)."
    )
    p.add_argument("--scenes", type=positive_int, help="scenes to render, 30 views each")
    p.add_argument("--steps", type=positive_int, help="gradient steps")
    p.add_argument("--view-weight", type=float, help="weight of the cross-view loss (0: off)")
    p.add_argument("--seed", type=int, default=0, help="seed of scenes, sampling and init")
    p.add_argument(
        "--prior-scenes",
        type=non_negative_int,
        help="scenes the size prior is fitted on, after the pretraining scenes (0: no prior)",
    )
    p.add_argument(
        "--coco",
        type=str,
        help="COCO128-style folder of real photos to pretrain on (e.g. ../shared/data/coco128)",
    )
    p.add_argument(
        "--raccoon",
        type=str,
        help="raccoon-set folder of real photos to pretrain on (e.g. ../shared/data/raccoon)",
    )
    p.add_argument(
        "--trunk",
        type=str,
        help="real-image shufflenet_v2_x0_5 weights for the backbone (default: the packaged copy)",
    )
    p.add_argument("--photo-crops", type=non_negative_int, help="random crops per photo")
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


def run_pretrain(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    import torch

    from scenes.pretraining import PretrainDataConfig, add_size_prior, run_pretraining
    from trainee.photos import PhotoError
    from trainee.pretrain import PretrainConfig
    from trainee.size_prior import SizePriorConfig
    from trainee.weights import BUILTIN, WeightsError

    torch.set_num_threads(2)
    optimisation = given_values(args, ("steps", "view_weight"))
    data = given_values(args, ("scenes", "prior_scenes", "coco", "raccoon", "trunk", "photo_crops"))
    config = PretrainDataConfig(
        **data,
        pretrain=PretrainConfig(seed=args.seed, **optimisation),
        size_prior=SizePriorConfig(seed=args.seed),
    )
    if args.size_prior_only:
        if not config.prior_scenes:
            parser.error("--size-prior-only needs --prior-scenes of at least 1")
        try:
            path = add_size_prior(config, args.out or BUILTIN)
        except (WeightsError, PhotoError) as exc:
            parser.error(str(exc))
    else:
        try:
            path = run_pretraining(config, args.out or BUILTIN)
        except (WeightsError, PhotoError) as exc:
            parser.error(str(exc))
    print(path)
    return 0


BENCH_FLAGS = ("detectors", "repeats", "seed", "threads")


def add_bench_arguments(p: argparse.ArgumentParser) -> None:
    p.description = "Benchmark a component; prints medians as JSON on stdout."
    p.add_argument(
        "component",
        choices=["trainee", "photos"],
        help="trainee: what a training step costs; photos: the base model on real photos",
    )
    photos = p.add_argument_group("photos (scenes.bench_photos.PhotoBenchConfig)")
    photos.add_argument("--coco", help="COCO128-style folder: class-agnostic AP50 on val2017")
    photos.add_argument("--rings", nargs="+", default=[], help="recorded scenes: P_0 on each")
    photos.add_argument(
        "--weights", nargs="+", default=["builtin"], help="base weights files to compare"
    )
    add_config_flags(
        p,
        BenchConfig,
        BENCH_FLAGS,
        types={"detectors": parse_names, "repeats": positive_int, "threads": positive_int},
    )


def run_bench(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from scenes.bench import bench_trainee
    from trainee.factory import DETECTORS

    if args.component == "photos":
        return run_bench_photos(args, parser)

    try:
        config = BenchConfig(**given_values(args, BENCH_FLAGS))
    except ValueError as exc:
        config_error(parser, exc, BENCH_FLAGS)
    unknown = [n for n in config.detectors if n not in DETECTORS]
    if unknown or not config.detectors:
        parser.error(f"--detectors: unknown {unknown or 'none given'}; choose from {DETECTORS}")
    print(json.dumps(bench_trainee(config), indent=2))
    return 0


def run_bench_photos(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from orbit.coco import RecordingError
    from scenes.bench_photos import PhotoBenchConfig, bench_photos

    try:
        config = PhotoBenchConfig(
            coco=args.coco,
            rings=tuple(args.rings),
            weights=tuple(args.weights),
            threads=args.threads or PhotoBenchConfig.threads,
        )
        print(json.dumps(bench_photos(config), indent=2))
    except (ValueError, RecordingError, OSError) as exc:  # PhotoError, WeightsError too
        parser.error(str(exc).splitlines()[0])
    return 0
