"""How long a track could hold: the shipped tracker against looser checks, on the same sweeps.

    python docs/experiments/scripts/track_headroom.py --styles flat varied --episodes 60
    python docs/experiments/scripts/track_headroom.py --styles flat varied --episodes 40 --n-obs 0-2
    python docs/experiments/scripts/track_headroom.py --scenes ../shared/data/rings/dino_ring

For each episode: start a track on the true box at the first view where the subject is visible
(on recorded scenes, a start that the episode's seed picks among the visible views), then sweep
right up to 30 views. Each tracker variant runs on the same views. A handed-out box is correct
when its IoU with the true box is above 0.5. Prints, per variant, the views a track holds and
its correct and wrong boxes per track: what a looser check would gain and what it would cost.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from agent.config import EvalConfig
from agent.env import OrbitEnv
from agent.evaluate import check_scenes, plan_episodes
from trainee.boxes import iou
from trainee.tracker import Tracker, TrackerConfig


def variants(base: TrackerConfig) -> dict[str, TrackerConfig]:
    loose = dataclasses.replace
    return {
        "shipped": base,
        "appearance 0.5": loose(base, min_appearance=0.5),
        "appearance 0.3": loose(base, min_appearance=0.3),
        "no appearance": loose(base, appearance="none"),
        "Nano score 0.9": loose(base, nano_min_score=0.9),
        "no checks": loose(
            base,
            appearance="none",
            nano_min_score=0.0,
            max_jump=10.0,
            min_visible_fraction=0.01,
            max_scale_step=100.0,
            max_scale_total=100.0,
        ),
    }


def sweep(tracker: Tracker, views: np.ndarray, truth: list, start: int) -> tuple[int, int]:
    """Correct and wrong boxes handed out over at most 30 views right of ``start``."""
    good = bad = 0
    for step in range(1, 31):
        view = (start + step) % len(views)
        box = tracker.update(views[view])
        if box is None:
            break
        if truth[view] is not None and iou(box, truth[view]) > 0.5:
            good += 1
        else:
            bad += 1
    return good, bad


def measure(config: EvalConfig, label: str) -> None:
    env_config = config.env_config()
    env = OrbitEnv(env_config)
    spaces = check_scenes(config.scenes, env_config.orbit.n_views, env_config.scene.image_size)
    tried = variants(env_config.tracker)
    counts: dict[str, list[tuple[int, int]]] = {name: [] for name in tried}
    for item in plan_episodes(config):
        env.reset(seed=item.seed, options=item.options(spaces))
        space = env.space
        truth = [space.box(v) for v in range(space.n_views)]
        visible = [v for v, box in enumerate(truth) if box is not None]
        if not visible:
            continue
        start = visible[item.seed % len(visible)] if config.scenes else visible[0]
        for name, tracker_config in tried.items():
            tracker = Tracker(tracker_config)
            tracker.init(space.views[start], truth[start])
            counts[name].append(sweep(tracker, space.views, truth, start))
    print(f"{label} ({len(counts['shipped'])} tracks)")
    print("| variant | views held | correct / track | wrong / track | precision |")
    print("|---|---|---|---|---|")
    for name, rows in counts.items():
        good, bad = np.asarray(rows, dtype=float).mean(axis=0)
        precision = good / max(good + bad, 1e-9)
        print(f"| {name} | {good + bad:.1f} | {good:.1f} | {bad:.2f} | {precision:.3f} |")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--styles", nargs="+", default=["flat"], choices=("flat", "varied"))
    p.add_argument("--seed", type=int, default=500)
    p.add_argument("--episodes", type=int, default=15)
    p.add_argument("--n-obs", default="10-15", help="obstacle range LO-HI of simulated scenes")
    p.add_argument("--texture-dir", default="../shared/data/coco128")
    p.add_argument("--scenes", nargs="*", default=[], help="recorded scenes (5 starts each)")
    args = p.parse_args()
    n_obs = tuple(int(v) for v in args.n_obs.split("-"))
    if args.scenes:
        measure(EvalConfig(seed=args.seed, episodes=1, scenes=tuple(args.scenes)), "recorded")
        return
    for style in args.styles:
        texture = {} if style == "flat" else {"texture_dir": args.texture_dir}
        config = EvalConfig(
            seed=args.seed, episodes=args.episodes, style=style, n_obs=n_obs, **texture
        )
        measure(config, f"{style}, seed {args.seed}, {args.n_obs} obstacles")


if __name__ == "__main__":
    main()
