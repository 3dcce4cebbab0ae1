"""Where a training run's time goes, from a cProfile dump of ``curiosity train``.

    python -m cProfile -o train.prof -m curiosity_cli train --episodes 16 --out /tmp/prof
    python docs/experiments/scripts/profile_summary.py train.prof

Prints each phase of the training loop as seconds and as a share of ``agent.train.train``.
The phases nest (a training round is part of an environment step), so shares do not add up.
"""

from __future__ import annotations

import pstats
import sys

TRAIN = ("agent/train.py", "train")
PHASES = (
    ("environment step", "agent/env.py", "step", None),
    ("  trainee training round", "trainee/fast.py", "training_round", None),
    ("  AP over the 30 views", "agent/env.py", "_evaluate", None),
    ("  tracker update", "trainee/tracker.py", "update", None),
    ("environment reset", "agent/env.py", "reset", None),
    ("  scene rendering", "scenes/scene.py", "render_space", None),
    ("  feature cache (prepare)", "trainee/fast.py", "prepare", None),
    ("acting: Q-network forward", "torch/nn/modules/module.py", "_wrapped_call_impl", TRAIN),
    ("DQN update (TD loss, backward, Adam)", "agent/train.py", "update", None),
)


def cumulative(stats: pstats.Stats, file: str, name: str, caller: tuple | None) -> float:
    """Cumulative seconds in ``file:name``; only the calls from ``caller`` when given."""
    total = 0.0
    for (path, _, fn), (_, _, _, ct, callers) in stats.stats.items():  # type: ignore[attr-defined]
        if not (path.endswith(file) and fn == name):
            continue
        if caller is None:
            total += ct
            continue
        for (cpath, _, cfn), (_, _, _, cct) in callers.items():
            if cpath.endswith(caller[0]) and cfn == caller[1]:
                total += cct
    return total


def main(path: str) -> None:
    stats = pstats.Stats(path)
    whole = cumulative(stats, "agent/train.py", "train", None)
    print(f"{'phase':40s} {'s':>8s} {'share':>7s}")
    print(f"{'training loop (agent.train.train)':40s} {whole:8.2f} {100.0:6.1f}%")
    for label, file, name, caller in PHASES:
        seconds = cumulative(stats, file, name, caller)
        print(f"{label:40s} {seconds:8.2f} {100 * seconds / whole:6.1f}%")


if __name__ == "__main__":
    main(sys.argv[1])
