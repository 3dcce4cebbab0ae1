"""One box, then stays, then a tracked sweep: how the trainee's box sizes follow the subject.

For each trainee variant (``--set FIELD=VALUE ...`` on CenterNetConfig; several variants are
separated by ``--vs``) and each scene (the real ring at its own scale and at drone scale, and
rendered scenes), from a few start views: label the start view with its true box, train 20
rounds on it, and score AP over the 30 views; then follow the box with the shipped tracker
view by view for 30 moves, training on each tracked box, and score again. Prints a markdown
table of the means.

usage (from the repository root; the drone-scale ring is written by ``shared/tools/pad_scene.py``):
  python docs/experiments/scripts/probe_real_trainee.py --ring ../shared/data/rings/dino_ring \\
      --drone-ring runs/real_ring_check/dino_ring_drone_scale --set --vs size_from_label=false \\
      --vs box_views=10
"""

from __future__ import annotations

import argparse
import dataclasses

import cv2
import numpy as np
import torch

from orbit.coco import read_space
from orbit.space import ExplorationSpace, square_resized
from scenes.scene import render_space
from scenes.world import SceneConfig
from trainee.fast import CenterNetConfig, CenterNetDetector
from trainee.metrics import average_precision
from trainee.tracker import Tracker


def parse_value(text: str) -> object:
    lowered = text.lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    if lowered == "none":
        return None
    try:
        return int(text)
    except ValueError:
        return float(text)


def episode(det: CenterNetDetector, space: ExplorationSpace, start: int) -> tuple[float, float]:
    views, gt = np.ascontiguousarray(space.views), space.boxes
    det.reset(seed=start)
    det.prepare(views)
    for _ in range(20):
        det.training_round(start, gt[start])
    after_stays = average_precision(det.detect(range(30)), gt)
    tracker, view, box = Tracker(), start, gt[start]
    tracker.init(views[start], box)
    for _ in range(30):
        if box is None:
            break
        det.training_round(view, box)
        view = (view + 1) % 30
        box = tracker.update(views[view])
    return after_stays, average_precision(det.detect(range(30)), gt)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ring", required=True)
    p.add_argument("--drone-ring", required=True)
    p.add_argument("--renders", type=int, default=5, help="rendered scenes (seeds 0..N-1)")
    p.add_argument("--set", nargs="*", default=[], help="the first variant's FIELD=VALUE")
    p.add_argument("--vs", action="append", nargs="*", default=[], help="another variant")
    args = p.parse_args()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    scenes = {
        "real ring": [square_resized(read_space(args.ring))],
        "real ring, drone scale": [square_resized(read_space(args.drone_ring))],
        "rendered": [render_space(SceneConfig(), s) for s in range(args.renders)],
    }
    print("| variant | " + " | ".join(scenes) + " |")
    print("|---|" + "---|" * len(scenes))
    for variant in [args.set, *args.vs]:
        fields = dict(item.split("=", 1) for item in variant)
        config = dataclasses.replace(
            CenterNetConfig(), **{k: parse_value(v) for k, v in fields.items()}
        )
        det = CenterNetDetector(config)
        cells = []
        for spaces in scenes.values():
            runs = [
                episode(det, space, start)
                for space in spaces
                for start in (0, 10, 20)
                if not np.isnan(space.boxes[start, 0])
            ]
            stays, swept = np.mean(runs, axis=0)
            cells.append(f"{stays:.3f} / {swept:.3f}")
        name = ", ".join(variant) or "shipped"
        print(f"| {name} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
