"""Answer every view of a SITL survey with the simulator's truth (a perfect operator).

``curiosity survey --sitl --out DIR`` writes the camera's frames to DIR, every view waiting for
the operator, and the simulator's own rendering of the orbit, with the subject's boxes, to
DIR/sitl_truth. This copies the survey to OUT and records, for each of its views, the truth's
box (or "not visible"), so ``curiosity evaluate --scenes OUT ...`` scores strategies on the
survey's real camera frames (JPEG from the stream, flown poses) against exact boxes.

usage: python docs/experiments/scripts/answer_with_truth.py SURVEY_DIR OUT_DIR
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np

from orbit.coco import read_document, read_space, set_annotation


def main(survey: Path, out: Path) -> None:
    truth = read_space(survey / "sitl_truth")
    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(survey, out, ignore=shutil.ignore_patterns("sitl_truth", "sitl.log"))
    images = sorted(read_document(out)["images"], key=lambda img: img["id"])
    if len(images) != len(truth.boxes):
        raise SystemExit(f"{survey}: {len(images)} views but {len(truth.boxes)} in its truth")
    for img, box in zip(images, truth.boxes, strict=True):
        set_annotation(out, img["id"], None if np.isnan(box[0]) else box, "sitl truth")
    print(out)


if __name__ == "__main__":
    if len(sys.argv) != 3:
        raise SystemExit(__doc__)
    main(Path(sys.argv[1]), Path(sys.argv[2]))
