"""``curiosity bench photos``: how well a base model finds objects in real photographs.

Two numbers, both of the base model before any online training:

* AP50 on COCO128's val2017 photos for "any object" (class-agnostic: every labelled object is
  a true box, every detection a claim of one), each photo letterboxed to the trainee's 128 px
  view as the trainee would see it. Reported for all objects and for those at least 8 px on the
  view (smaller ones are a few cells of texture at 128 px).
* P_0 on recorded scenes (real photo rings such as ``shared/data/rings/dino_ring``): the AP of
  the subject over the ring's views, as ``curiosity evaluate`` scores it at step 0.

A strategy's learning on the ring is measured by ``curiosity evaluate --scenes`` (the recipe is
in docs/trainee.md); this command answers only "does the base model see real objects at all".
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from trainee.detector import Detector

MIN_SIDE_PX = 8.0
"""Objects with a shorter side than this on the 128 px view form the "small" remainder."""


@dataclass(frozen=True)
class PhotoBenchConfig:
    """What ``bench photos`` measures."""

    coco: str | None = None
    """A COCO128-style folder (``images/val2017``, ``object_detection/labels/val2017``)."""
    rings: tuple[str, ...] = ()
    """Recorded scenes (COCO ``annotations.json`` + images) to report P_0 on."""
    weights: tuple[str, ...] = ("builtin",)
    """Base weights files to compare ("builtin": the package's)."""
    threads: int = 2
    """torch intra-op threads."""

    def __post_init__(self) -> None:
        if self.coco is None and not self.rings:
            raise ValueError("give coco and/or rings: there is nothing to measure")
        if not self.weights:
            raise ValueError("weights: give at least one file (or builtin)")


def coco_ap50(detector: Detector, coco: Path, size: int = 128) -> dict:
    """Class-agnostic AP50 of ``detector`` on the val2017 photos of a COCO128-style folder."""
    from trainee.metrics import multi_object_ap
    from trainee.photos import photo_views, read_yolo

    photos = read_yolo(
        coco / "images" / "val2017", coco / "object_detection" / "labels" / "val2017"
    )
    views, boxes = photo_views(photos, size, 0, np.random.default_rng(0), min_box_px=0.0)
    detections = []
    for i in range(0, len(views), 32):
        detections += detector.detect(views[i : i + 32])
    big = [b[np.minimum(b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]) >= MIN_SIDE_PX] for b in boxes]
    return {
        "photos": len(views),
        "objects": int(sum(len(b) for b in boxes)),
        "objects_8px": int(sum(len(b) for b in big)),
        "ap50_all": round(multi_object_ap(detections, boxes), 4),
        "ap50_8px": round(multi_object_ap(detections, big), 4),
    }


def ring_p0(detector: Detector, scene: Path) -> float:
    """P_0 of ``detector`` on a recorded scene, its views resized as ``evaluate`` does."""
    from orbit.coco import read_space
    from orbit.space import square_resized
    from trainee.metrics import average_precision

    space = square_resized(read_space(scene))
    views = np.ascontiguousarray(space.views)
    detector.prepare(views)
    return round(average_precision(detector.detect(range(len(views))), space.boxes), 4)


def bench_photos(config: PhotoBenchConfig) -> dict:
    """All measurements, per weights file, as one JSON-serialisable dictionary."""
    import torch

    from trainee.fast import CenterNetConfig, CenterNetDetector

    torch.set_num_threads(config.threads)
    results: dict = {"view_px": 128, "weights": {}}
    for weights in config.weights:
        detector = CenterNetDetector(CenterNetConfig(weights=weights))
        detector.reset(seed=0)
        row: dict = {}
        if config.coco is not None:
            row["coco128_val"] = coco_ap50(detector, Path(config.coco))
        for ring in config.rings:
            row.setdefault("p0", {})[Path(ring).name] = ring_p0(detector, Path(ring))
        results["weights"][weights] = row
    return results
