"""Measure how far a tracked box is carried when the drone sweeps after one ask.

    python docs/experiments/scripts/track_sweep.py --style flat --seed 500
    python docs/experiments/scripts/track_sweep.py --style varied --seed 500 --stays 20
    python docs/experiments/scripts/track_sweep.py --scenes ../shared/data/rings/dino_ring

For each of the set's episodes: move right to the first view where the subject is visible, ask
there, stay ``--stays`` steps, then move right until the track ends (at most 40 moves). Prints
the views each track held and why the tracks ended (``Tracker.failure``), the number that
decides whether an agent gains more from staying on its box or from carrying it round.
"""

from __future__ import annotations

import argparse
import collections

import numpy as np

from agent.config import EvalConfig
from agent.env import OrbitEnv
from agent.evaluate import check_scenes, plan_episodes
from agent.steps import REQUEST, RIGHT, STAY


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--style", default="flat", choices=("flat", "varied", "mixed"))
    p.add_argument("--seed", type=int, default=500)
    p.add_argument("--episodes", type=int, default=15)
    p.add_argument("--stays", type=int, default=0)
    p.add_argument("--texture-dir", default="../shared/data/coco128")
    p.add_argument("--scenes", nargs="*", default=[], help="recorded scenes (5 starts each)")
    args = p.parse_args()
    texture = {} if args.style == "flat" else {"texture_dir": args.texture_dir}
    config = EvalConfig(
        seed=args.seed,
        episodes=args.episodes,
        style=args.style,
        scenes=tuple(args.scenes),
        **texture,
    )
    env_config = config.env_config()
    env = OrbitEnv(env_config)
    spaces = check_scenes(config.scenes, env_config.orbit.n_views, env_config.scene.image_size)
    reasons: collections.Counter[str] = collections.Counter()
    held = []
    for item in plan_episodes(config):
        env.reset(seed=item.seed, options=item.options(spaces))
        for _ in range(env.space.n_views):
            if env.space.box(env.view) is not None:
                break
            env.step(RIGHT)
        env.step(REQUEST)
        if env.tracked is None:
            reasons["no track (nothing visible, or too small)"] += 1
            continue
        for _ in range(args.stays):
            env.step(STAY)
        moves = 0
        while env.tracked is not None and moves < 40:
            env.step(RIGHT)
            moves += 1
        held.append(moves)
        reasons[(env.tracker.failure or "held").split(" (")[0].split(":")[0]] += 1
    where = " ".join(args.scenes) or f"{args.style} seed {args.seed}"
    print(
        f"{where}, {args.stays} stays: views held median "
        f"{np.median(held):.0f}, mean {np.mean(held):.1f}, {sorted(held)}"
    )
    for reason, n in reasons.most_common():
        print(f"  {n:3d}  {reason}")


if __name__ == "__main__":
    main()
