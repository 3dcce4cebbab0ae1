"""Real labelled photographs as square trainee views: readers for the two formats the project
pretrains and checks on (YOLO label folders, as COCO128 ships, and VOC-style CSV, as the
raccoon set ships) and the crops that turn a photo of any shape into 128 px views.

Why crops: the trainee sees square views of a fixed size, and a photo is rarely square. A
letterboxed copy (the whole photo, padded) shows objects as small as a drone sees them; square
crops of part of the photo show them as large as a close orbit does, up to the whole frame.
Both are needed: the base model must find a subject from about 8 px to the whole view.

Nothing here knows of scenes or orbits; the pretraining data builder (``scenes.pretraining``)
and the benchmarks (``scenes.bench``) call it with the folders they are given.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from trainee.augment import opencv_matrix

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


class PhotoError(ValueError):
    """A photo folder or label file that cannot be read; the message names it."""


@dataclass(frozen=True)
class Photo:
    """One photograph and its object boxes (x0, y0, x1, y1 in its pixels)."""

    name: str
    image: np.ndarray
    """(H, W, 3) uint8 RGB."""
    boxes: np.ndarray
    """(k, 4) float64."""


def _read_rgb(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise PhotoError(f"{path}: not a readable image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_yolo(images: Path, labels: Path) -> list[Photo]:
    """Photos of ``images`` with YOLO labels (``class cx cy w h``, normalised) from ``labels``;
    a photo without a label file has no objects. Classes are ignored: the base model is a
    detector of "any object"."""
    images, labels = Path(images), Path(labels)
    if not images.is_dir():
        raise PhotoError(f"{images}: not a folder of images")
    photos = []
    for path in sorted(p for p in images.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES):
        image = _read_rgb(path)
        h, w = image.shape[:2]
        rows = np.zeros((0, 5))
        label = labels / f"{path.stem}.txt"
        if label.is_file():
            try:
                rows = np.loadtxt(label, ndmin=2).reshape(-1, 5)
            except ValueError as exc:
                raise PhotoError(f"{label}: not YOLO labels (class cx cy w h): {exc}") from None
        cx, cy, bw, bh = rows[:, 1] * w, rows[:, 2] * h, rows[:, 3] * w, rows[:, 4] * h
        boxes = np.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], axis=1)
        photos.append(Photo(path.name, image, np.clip(boxes, 0, [w, h, w, h])))
    if not photos:
        raise PhotoError(f"{images}: no images ({', '.join(IMAGE_SUFFIXES)})")
    return photos


def read_csv_boxes(table: Path, images: Path) -> list[Photo]:
    """Photos named in a CSV with ``filename, xmin, ymin, xmax, ymax`` columns (the raccoon
    set's ``train_labels.csv``), one row per box, read from ``images``."""
    table, images = Path(table), Path(images)
    try:
        with table.open(newline="") as f:
            rows = list(csv.DictReader(f))
        by_name: dict[str, list[list[float]]] = {}
        for row in rows:
            box = [float(row[k]) for k in ("xmin", "ymin", "xmax", "ymax")]
            by_name.setdefault(row["filename"], []).append(box)
    except (OSError, KeyError, ValueError, csv.Error) as exc:
        raise PhotoError(
            f"{table}: not a box table (filename,xmin,ymin,xmax,ymax): {exc}"
        ) from None
    photos = []
    for name in sorted(by_name):
        image = _read_rgb(images / name)
        h, w = image.shape[:2]
        boxes = np.clip(np.array(by_name[name], dtype=np.float64), 0, [w, h, w, h])
        photos.append(Photo(name, image, boxes))
    if not photos:
        raise PhotoError(f"{table}: no rows")
    return photos


def square_view(
    photo: Photo, window: tuple[float, float, float], size: int, min_kept: float = 0.5
) -> tuple[np.ndarray, np.ndarray]:
    """The square ``window`` (x0, y0, side in photo pixels; it may reach past the photo, which
    is padded black) resized to ``size``, and the boxes that keep at least ``min_kept`` of their
    area inside it, clipped and in view pixels."""
    x0, y0, side = window
    scale = size / side
    matrix = np.array([[scale, 0.0, -x0 * scale], [0.0, scale, -y0 * scale]])
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    view = cv2.warpAffine(
        photo.image, opencv_matrix(matrix), (size, size), flags=interp, borderValue=(0, 0, 0)
    )
    boxes = (photo.boxes - [x0, y0, x0, y0]) * scale
    clipped = np.clip(boxes, 0, size)
    area = np.prod(boxes[:, 2:] - boxes[:, :2], axis=1)
    kept = np.prod(np.maximum(clipped[:, 2:] - clipped[:, :2], 0), axis=1)
    keep = kept >= min_kept * np.maximum(area, 1e-9)
    return view, clipped[keep]


def letterbox_window(photo: Photo) -> tuple[float, float, float]:
    """The window of the whole photo, centred on a square of its longer side."""
    h, w = photo.image.shape[:2]
    side = float(max(h, w))
    return (w - side) / 2, (h - side) / 2, side


def photo_views(
    photos: list[Photo], size: int, crops: int, rng: np.random.Generator, min_box_px: float = 3.0
) -> tuple[np.ndarray, list[np.ndarray]]:
    """Per photo its letterboxed view and ``crops`` random square crops (a side of 40-100% of
    the photo's shorter side), as (M, size, size, 3) views and their boxes; boxes smaller than
    ``min_box_px`` on the view are dropped (too small to be a fair positive or negative)."""
    views, boxes = [], []
    for photo in photos:
        h, w = photo.image.shape[:2]
        windows = [letterbox_window(photo)]
        for _ in range(crops):
            side = float(rng.uniform(0.4, 1.0)) * min(h, w)
            windows.append((rng.uniform(0, w - side), rng.uniform(0, h - side), side))
        for window in windows:
            view, b = square_view(photo, window, size)
            big = np.minimum(b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]) >= min_box_px
            views.append(view)
            boxes.append(b[big])
    return np.stack(views), boxes
