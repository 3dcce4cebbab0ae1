"""``curiosity bench trainee``: what one environment step costs the trainee, per detector.

An agent-training step runs one training round and one AP evaluation over all 30 views, so
their sum is the number that decides how long agent training takes. Everything is measured on
a real rendered scene, in one process, so the fast / naive ratio compares like with like.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from scenes.scene import render_space
from scenes.world import SceneConfig
from trainee.factory import make_detector
from trainee.metrics import average_precision
from trainee.tracker import Tracker

EPISODE_STEPS = 100
"""Steps over which an episode's one-off preparation is amortised (the paper's T)."""


@dataclass(frozen=True)
class BenchConfig:
    """What ``bench trainee`` measures."""

    detectors: tuple[str, ...] = ("fast", "naive", "ssd300")
    """Detectors to measure."""
    repeats: int = 30
    """Timed repetitions per measurement for the CenterNet detectors (SSD300 uses a fifth)."""
    seed: int = 0
    """Scene seed."""
    threads: int = 2
    """torch intra-op threads."""


def _median_ms(fn: Callable[[], object], repeats: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1000.0 * statistics.median(times)


def bench_detector(name: str, views: np.ndarray, boxes: np.ndarray, repeats: int) -> dict:
    detector = make_detector(name)
    detector.reset(seed=0)
    start = time.perf_counter()
    detector.prepare(views)
    prepare_ms = 1000.0 * (time.perf_counter() - start)
    labelled = np.flatnonzero(~np.isnan(boxes[:, 0]))
    cycle = iter(np.resize(labelled, 10_000))

    def round_() -> float:
        v = int(next(cycle))
        return detector.training_round(v, boxes[v])

    def ap() -> float:
        return average_precision(detector.detect(range(len(views))), boxes)

    train_ms = _median_ms(round_, repeats)
    ap_ms = _median_ms(ap, repeats)
    detect_ms = _median_ms(lambda: detector.detect(views[:1]), repeats)
    step_ms = train_ms + ap_ms + prepare_ms / EPISODE_STEPS
    return {
        "prepare_ms": round(prepare_ms, 3),
        "training_round_ms": round(train_ms, 3),
        "ap_eval_30_views_ms": round(ap_ms, 3),
        "detect_one_image_ms": round(detect_ms, 3),
        "step_ms": round(step_ms, 3),
    }


def bench_tracker(views: np.ndarray, boxes: np.ndarray, repeats: int) -> float:
    """Median ms of a tracker update from one view to its neighbour."""
    first = int(np.flatnonzero(~np.isnan(boxes[:, 0]))[0])
    tracker = Tracker()

    def update() -> None:
        tracker.init(views[first], boxes[first])
        tracker.update(views[(first + 1) % len(views)])

    init_ms = _median_ms(lambda: tracker.init(views[first], boxes[first]), repeats)
    return _median_ms(update, repeats) - init_ms


def bench_trainee(config: BenchConfig) -> dict:
    """All measurements as one JSON-serialisable dictionary."""
    import torch  # here, so that the config above imports without it (for the CLI)

    torch.set_num_threads(config.threads)
    cv2.setNumThreads(1)
    space = render_space(SceneConfig(), config.seed)
    views, boxes = np.ascontiguousarray(space.views), space.boxes
    results: dict = {
        "scene_seed": config.seed,
        "views": int(views.shape[0]),
        "image_size": int(views.shape[1]),
        "torch_threads": config.threads,
        "step_ms_includes": "training round + AP over 30 views + prepare / 100",
        "tracker_update_ms": round(bench_tracker(views, boxes, config.repeats), 3),
        "detectors": {},
    }
    for name in config.detectors:
        repeats = max(3, config.repeats // 5) if name == "ssd300" else config.repeats
        results["detectors"][name] = bench_detector(name, views, boxes, repeats)
    if "fast" in config.detectors and "naive" in config.detectors:
        results.update(paired_step_ratio(views, boxes, config.repeats))
    return results


def paired_step_ratio(views: np.ndarray, boxes: np.ndarray, repeats: int, block: int = 4) -> dict:
    """fast / naive cost of an agent-training step, from interleaved blocks of measurements.

    This machine's speed drifts by tens of percent within a minute, so timing one detector and
    then the other moved the ratio from 7x to 12x between runs. Here each repetition times
    ``block`` steps (round + AP) of one detector, then of the other, and the ratio is the median
    of the per-block ratios. Blocks rather than single steps, because the first fast step after
    a naive one runs with caches the naive network has flushed, which never happens in agent
    training, where only the fast detector runs.
    """
    steps = {}
    for name in ("fast", "naive"):
        detector = make_detector(name)
        detector.reset(seed=0)
        start = time.perf_counter()
        detector.prepare(views)
        steps[name] = (detector, 1000.0 * (time.perf_counter() - start) / EPISODE_STEPS)
    labelled = np.flatnonzero(~np.isnan(boxes[:, 0]))
    ratios, fast_ms = [], []
    for r in range(repeats + 1):
        per_step = {}
        for name, (detector, prepare_share) in steps.items():
            start = time.perf_counter()
            for k in range(block):
                v = int(labelled[(r * block + k) % len(labelled)])
                detector.training_round(v, boxes[v])
                average_precision(detector.detect(range(len(views))), boxes)
            per_step[name] = 1000.0 * (time.perf_counter() - start) / block + prepare_share
        if r:  # the first block warms up
            ratios.append(per_step["fast"] / per_step["naive"])
            fast_ms.append(per_step["fast"])
    return {
        "paired_fast_step_ms": round(statistics.median(fast_ms), 3),
        "fast_over_naive_step": round(statistics.median(ratios), 4),
        "naive_over_fast_step": round(1.0 / statistics.median(ratios), 2),
    }
