"""Benchmark: environment steps per second of `curiosity train` in one process and on Ray
actors, side by side in one run on this machine, with the learner's costs.

    python docs/experiments/scripts/ray_throughput.py --episodes 32 --actors 2
    python docs/experiments/scripts/ray_throughput.py --texture-dir ../shared/data/coco128

Each mode trains the same configuration (the defaults, with learning from the 400th step so
that updates run, no periodic evaluation and one checkpoint at the end) into its own
temporary directory. The rate is counted from the end of the first round to the last (start-up
is not acting: the Ray run spends it starting the cluster and the actors' environments) and
also over the whole call. Prints a table, and the Ray run's throughput.json.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from agent.config import ClusterConfig, TrainConfig
from agent.learner import Learner

MARKS: list[tuple[float, int, int]] = []
"""(time, env steps, updates) at the end of each finished round, in the learner."""

_finish = Learner.finish_round


def _marked(self: Learner, played, steps_per_s=None) -> None:
    _finish(self, played, steps_per_s)
    MARKS.append((time.perf_counter(), self.counters["env_steps"], self.counters["updates"]))


Learner.finish_round = _marked  # type: ignore[method-assign]


def measure(name: str, run, *args) -> dict[str, float | str]:
    MARKS.clear()
    t0 = time.perf_counter()
    run(*args)
    wall = time.perf_counter() - t0
    (t1, s1, u1), (t2, s2, u2) = MARKS[0], MARKS[-1]
    return {
        "mode": name,
        "steps": s2,
        "wall_s": wall,
        "steps_per_s_whole": s2 / wall,
        "steps_per_s": (s2 - s1) / (t2 - t1),
        "updates_per_s": (u2 - u1) / (t2 - t1),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--episodes", type=int, default=32)
    p.add_argument("--actors", type=int, default=2)
    p.add_argument("--threads", default="1,2", help="single-process torch threads to try")
    p.add_argument(
        "--learner-threads",
        type=int,
        default=TrainConfig().threads,
        help="torch threads of the Ray run's learner (default: train's own default)",
    )
    p.add_argument(
        "--texture-dir",
        default=None,
        help="train run V1's recipe instead of the defaults: the varied world with these photo "
        "textures, budgets 100 and 240, the coverage and trainee inputs",
    )
    args = p.parse_args()
    from agent.distributed import train_distributed
    from agent.train import train

    base = TrainConfig(
        episodes=args.episodes, learning_starts=400, eval_every=0, checkpoint_every=10_000,
        rerun=False, threads=1,
    )  # fmt: skip
    if args.texture_dir is not None:
        base = TrainConfig(
            **{**base.__dict__, "style": "varied", "texture_dir": args.texture_dir,
               "budgets": (100, 240), "coverage_input": True, "trainee_input": True}
        )  # fmt: skip
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for threads in (int(t) for t in args.threads.split(",")):
            config = TrainConfig(**{**base.__dict__, "threads": threads})
            out = Path(tmp) / f"single{threads}"
            rows.append(measure(f"one process, {threads} threads", train, config, out))
        cluster = ClusterConfig(address="auto", actors=args.actors)
        out = Path(tmp) / "ray"
        learner = TrainConfig(**{**base.__dict__, "threads": args.learner_threads})
        name = f"Ray, {args.actors} actors"
        rows.append(measure(name, train_distributed, learner, cluster, out))
        throughput = json.loads((out / "throughput.json").read_text())
        alone = learner_alone(learner, out)
    best = max(r["steps_per_s"] for r in rows[:-1])
    print("| mode | env steps | wall s | steps/s (after round 1) | steps/s (whole) | updates/s |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['mode']} | {r['steps']} | {r['wall_s']:.1f} | {r['steps_per_s']:.1f} | "
            f"{r['steps_per_s_whole']:.1f} | {r['updates_per_s']:.2f} |"
        )
    print(f"\nRay / best single process: {rows[-1]['steps_per_s'] / best:.2f}x")
    print("\nthroughput.json of the Ray run:", json.dumps(throughput, indent=2))
    print("\nthe learner alone (nothing else running):", json.dumps(alone, indent=2))


def learner_alone(config: TrainConfig, run_dir: Path) -> dict[str, float]:
    """What bounds a learner on a bigger cluster: the seconds of one update (1 and 2 torch
    threads), and of taking in a round (unpickling it, replay, logs, snapshot) per env step,
    measured on the single-process run's replay with nothing else running."""
    import pickle

    import torch

    from agent.env import OrbitEnv
    from agent.rounds import play_round
    from agent.training_support import deterministic

    out: dict[str, float] = {}
    with deterministic(1):
        learner = Learner(config, run_dir, resume=True)
        for threads in (1, 2):
            torch.set_num_threads(threads)
            learner.update()  # warm
            t = time.perf_counter()
            for _ in range(10):
                learner.update()
            out[f"update_s_{threads}_threads"] = (time.perf_counter() - t) / 10
        torch.set_num_threads(1)
        envs = [OrbitEnv(config.env_config()) for _ in range(config.n_envs)]
        ids = list(range(learner.episode, learner.episode + config.n_envs))
        played = play_round(learner.q_net, envs, config, ids, learner.rng)
        t = time.perf_counter()
        played = pickle.loads(pickle.dumps(played))
        learner.finish_round(played)
        out["ingest_s_per_step"] = (time.perf_counter() - t) / played.steps
        out["bytes_per_step"] = len(pickle.dumps(played)) / played.steps
        out["acting_steps_per_s_1_thread"] = played.steps / played.elapsed_s
    return out


if __name__ == "__main__":
    main()
