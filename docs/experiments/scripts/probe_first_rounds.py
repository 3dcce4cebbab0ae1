"""AP over a recorded scene's 30 views after each of the first three rounds on one true box.

usage: python docs/experiments/scripts/probe_first_rounds.py SCENE_DIR
(SCENE_DIR: an annotated scene, e.g. a SITL survey answered by answer_with_truth.py)
"""

from __future__ import annotations

import sys

import numpy as np
import torch

from orbit.coco import read_space
from orbit.space import square_resized
from trainee.fast import CenterNetConfig, CenterNetDetector
from trainee.metrics import average_precision

VARIANTS = [
    {"probe_steps": 0},
    {},
    {"probe_steps": 0, "steps_per_round": 1},
    {"probe_steps": 0, "lr": 5e-4},
]


def main(scene: str) -> None:
    torch.set_num_threads(1)
    space = square_resized(read_space(scene))
    views, truth = np.ascontiguousarray(space.views), space.boxes
    for fields in VARIANTS:
        det = CenterNetDetector(CenterNetConfig(**fields))
        curves = []
        for start in (0, 6, 12, 18, 24):
            if np.isnan(truth[start, 0]):
                continue
            det.reset(seed=start)
            det.prepare(views)
            curve = [average_precision(det.detect(range(30)), truth)]
            for _ in range(3):
                det.training_round(start, truth[start])
                curve.append(average_precision(det.detect(range(30)), truth))
            curves.append(curve)
        print(fields or "shipped", np.round(np.mean(curves, axis=0), 3), flush=True)


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit(__doc__)
    main(sys.argv[1])
