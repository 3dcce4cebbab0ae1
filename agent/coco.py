"""Exploration spaces on disk, in COCO format: the format of simulated scenes and recorded orbits.

Layout of a scene directory::

    DIR/annotations.json   COCO: one image per view, at most one "subject" box per image
    DIR/images/view_NN.png the views (any format OpenCV reads; PNG keeps simulation lossless)

Each COCO image carries two extra fields, ``azimuth_deg`` and ``visible_fraction`` (null when
unknown, as for real imagery). ``info`` holds the scene's metadata. Reading validates everything
and names the file and field at fault, because a recording is usually made once, in the field,
and a silent misread would corrupt every evaluation run on it.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from agent.space import ExplorationSpace
from trainee.boxes import BoxError, validate_box, xywh_to_xyxy, xyxy_to_xywh

ANNOTATIONS = "annotations.json"
IMAGE_DIR = "images"
CATEGORY = {"id": 1, "name": "subject", "supercategory": "object"}


class RecordingError(ValueError):
    """A scene directory that cannot be loaded; the message names the file and the problem."""


def view_file_name(view: int) -> str:
    return f"{IMAGE_DIR}/view_{view:02d}.png"


def coco_annotation(annotation_id: int, image_id: int, box: np.ndarray) -> dict[str, Any]:
    """The COCO annotation of the subject's xyxy ``box`` in image ``image_id``."""
    bbox = [round(v, 3) for v in xyxy_to_xywh(box)]
    return {
        "id": annotation_id,
        "image_id": image_id,
        "category_id": CATEGORY["id"],
        "bbox": bbox,
        "area": round(bbox[2] * bbox[3], 3),
        "iscrowd": 0,
    }


def coco_document(space: ExplorationSpace, file_names: list[str]) -> dict[str, Any]:
    """The COCO dictionary of a space whose images are (or will be) at ``file_names``."""
    height, width = space.image_size
    images, annotations = [], []
    for i in range(space.n_views):
        vis = float(space.visible_fraction[i])
        images.append(
            {
                "id": i + 1,
                "file_name": file_names[i],
                "width": width,
                "height": height,
                "azimuth_deg": float(space.azimuths_deg[i]),
                "visible_fraction": None if math.isnan(vis) else round(vis, 6),
            }
        )
        box = space.box(i)
        if box is not None:
            annotations.append(coco_annotation(len(annotations) + 1, i + 1, box))
    return {
        "info": {"description": "Curiosity exploration space", **space.metadata},
        "images": images,
        "annotations": annotations,
        "categories": [CATEGORY],
    }


def write_space(space: ExplorationSpace, directory: Path) -> Path:
    """Write views and annotations under ``directory``; returns the annotations path."""
    directory = Path(directory)
    (directory / IMAGE_DIR).mkdir(parents=True, exist_ok=True)
    names = [view_file_name(i) for i in range(space.n_views)]
    for name, view in zip(names, space.views, strict=True):
        if not cv2.imwrite(str(directory / name), cv2.cvtColor(view, cv2.COLOR_RGB2BGR)):
            raise OSError(f"could not write {directory / name}")
    path = directory / ANNOTATIONS
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(coco_document(space, names), indent=1))
    tmp.replace(path)
    return path


def _require(cond: bool, path: Path, message: str) -> None:
    if not cond:
        raise RecordingError(f"{path}: {message}")


def read_space(directory: Path) -> ExplorationSpace:
    """Load a scene directory, validating it; raises :class:`RecordingError` on any fault."""
    directory = Path(directory)
    path = directory / ANNOTATIONS
    _require(path.is_file(), path, "missing (not a scene directory?)")
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RecordingError(f"{path}: not valid JSON ({exc})") from exc
    _require(isinstance(doc, dict), path, "top level must be an object")
    images = doc.get("images")
    _require(
        isinstance(images, list) and len(images) > 0, path, "'images' must be a non-empty list"
    )
    by_id: dict[int, int] = {}
    views, azimuths, fractions = [], [], []
    size: tuple[int, int] | None = None
    for k, img in enumerate(images):
        where = f"images[{k}]"
        _require(isinstance(img, dict), path, f"{where} must be an object")
        for key in ("id", "file_name", "azimuth_deg"):
            _require(key in img, path, f"{where} lacks '{key}'")
        _require(img["id"] not in by_id, path, f"{where} repeats image id {img['id']}")
        az = img["azimuth_deg"]
        _require(
            isinstance(az, int | float) and math.isfinite(az), path, f"{where}.azimuth_deg bad"
        )
        file = directory / str(img["file_name"])
        _require(file.is_file(), file, f"missing view ({where})")
        bgr = cv2.imread(str(file), cv2.IMREAD_COLOR)
        _require(bgr is not None, file, f"unreadable image ({where})")
        h, w = bgr.shape[:2]
        if size is None:
            size = (h, w)
        _require((h, w) == size, file, f"is {w}x{h} but earlier views are {size[1]}x{size[0]}")
        vis = img.get("visible_fraction")
        _require(
            vis is None or (isinstance(vis, int | float) and 0.0 <= vis <= 1.0),
            path,
            f"{where}.visible_fraction must be null or in [0, 1]",
        )
        by_id[img["id"]] = k
        views.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        azimuths.append(float(az) % 360.0)
        fractions.append(math.nan if vis is None else float(vis))
    rounded = np.round(np.asarray(azimuths), 3)
    dupes = sorted({float(a) for a in rounded if (rounded == a).sum() > 1})
    _require(not dupes, path, f"duplicate azimuths {dupes}")
    assert size is not None
    boxes = np.full((len(images), 4), np.nan)
    for k, ann in enumerate(doc.get("annotations", [])):
        where = f"annotations[{k}]"
        _require(isinstance(ann, dict) and "image_id" in ann, path, f"{where} lacks 'image_id'")
        idx = by_id.get(ann["image_id"])
        _require(idx is not None, path, f"{where} refers to unknown image {ann['image_id']}")
        assert idx is not None
        _require(np.isnan(boxes[idx, 0]), path, f"{where}: image {ann['image_id']} has two boxes")
        try:
            xyxy = xywh_to_xyxy(ann.get("bbox"))
            boxes[idx] = validate_box(xyxy, size[1], size[0])
        except (BoxError, TypeError, ValueError) as exc:
            raise RecordingError(f"{path}: {where}.bbox rejected: {exc}") from exc
    order = np.argsort(np.asarray(azimuths), kind="stable")
    info = doc.get("info") if isinstance(doc.get("info"), dict) else {}
    return ExplorationSpace(
        views=np.stack(views)[order],
        boxes=boxes[order],
        azimuths_deg=np.asarray(azimuths)[order],
        visible_fraction=np.asarray(fractions)[order],
        metadata={k: v for k, v in info.items() if k != "description"},
    )
