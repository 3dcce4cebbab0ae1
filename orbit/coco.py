"""Exploration spaces on disk, in COCO format: the format of simulated scenes and recorded orbits.

Layout of a scene directory::

    DIR/annotations.json   COCO: one image per view, at most one "subject" box per image
    DIR/images/view_NN.png the views (any format OpenCV reads; PNG keeps simulation lossless)

Each COCO image carries extra fields: ``azimuth_deg``, ``visible_fraction`` (null when unknown,
as for real imagery) and ``annotated`` (absent means true). A surveyed orbit is written with
``annotated: false`` on every view until the operator has answered for it (``set_annotation``),
because "no box" must mean "the operator saw no subject", never "nobody looked yet". ``info``
holds the scene's metadata. Reading validates everything and names the file and field at fault,
because a recording is usually made once, in the field, and a silent misread would corrupt
every evaluation run on it.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from PIL import Image

from orbit.bounded_json import JSONLimitError, loads
from orbit.durable import write_json_atomic
from orbit.space import ExplorationSpace
from trainee.boxes import BoxError, validate_box, xywh_to_xyxy, xyxy_to_xywh

ANNOTATIONS = "annotations.json"
IMAGE_DIR = "images"
CATEGORY = {"id": 1, "name": "subject", "supercategory": "object"}
MAX_DOCUMENT_BYTES = 32 * 1024 * 1024
"""Largest annotations.json read (30 views take about 10 kB; a long survey a few MB)."""
MAX_DOCUMENT_DEPTH = 8
"""COCO nests objects in lists in objects a few levels deep, no more."""
MAX_VIEW_BYTES = 64 * 1024 * 1024
"""Largest view file read."""
MAX_VIEW_PIXELS = 4096 * 4096
"""Largest view decoded (a 4K frame has 8.3 million pixels), checked from the file's header."""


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


def coco_document(
    space: ExplorationSpace,
    file_names: list[str],
    annotated: bool = True,
    extras: list[dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """The COCO dictionary of a space whose images are (or will be) at ``file_names``.

    ``annotated=False`` marks every view as not yet looked at (a fresh survey). ``extras[i]``
    adds JSON fields to image ``i`` (a survey's frame id and measured pose), kept by readers."""
    height, width = space.image_size
    if extras is not None and len(extras) != space.n_views:
        raise ValueError(f"extras: {len(extras)} entries for {space.n_views} views")
    images, boxes = [], []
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
                "annotated": annotated,
            }
        )
        extra = extras[i] if extras is not None else {}
        if clash := sorted(images[-1].keys() & extra.keys()):
            raise ValueError(f"extras[{i}] would overwrite {clash}")
        images[-1].update(extra)
        box = space.box(i)
        if box is not None:
            boxes.append((i + 1, box))
    return coco_of_boxes("Curiosity exploration space", space.metadata, images, boxes)


def coco_of_boxes(
    description: str,
    info: dict[str, Any],
    images: list[dict[str, Any]],
    boxes: list[tuple[int, Any]],
) -> dict[str, Any]:
    """A COCO document of the one "subject" category: ``boxes`` are (image id, xyxy box) pairs,
    numbered as annotations in their order. Scenes and the operator's annotations share it."""
    annotations = [coco_annotation(k + 1, image_id, box) for k, (image_id, box) in enumerate(boxes)]
    return {
        "info": {"description": description, **info},
        "images": images,
        "annotations": annotations,
        "categories": [CATEGORY],
    }


def write_space(
    space: ExplorationSpace,
    directory: Path,
    annotated: bool = True,
    extras: list[dict[str, Any]] | None = None,
) -> Path:
    """Write views and annotations under ``directory``; returns the annotations path.

    ``annotated=False``: a survey, whose views still wait for the operator's answers.
    ``extras``: per-image fields, as in :func:`coco_document`."""
    directory = Path(directory)
    (directory / IMAGE_DIR).mkdir(parents=True, exist_ok=True)
    names = [view_file_name(i) for i in range(space.n_views)]
    for name, view in zip(names, space.views, strict=True):
        if not cv2.imwrite(str(directory / name), cv2.cvtColor(view, cv2.COLOR_RGB2BGR)):
            raise OSError(f"could not write {directory / name}")
    path = directory / ANNOTATIONS
    write_json_atomic(path, coco_document(space, names, annotated, extras), indent=1)
    return path


def _require(cond: bool, path: Path, message: str) -> None:
    if not cond:
        raise RecordingError(f"{path}: {message}")


def read_document(directory: Path) -> dict[str, Any]:
    """The parsed ``annotations.json`` of a scene directory, its size, nesting and the types of
    its images and annotations checked (:func:`check_document`)."""
    path = Path(directory) / ANNOTATIONS
    _require(path.is_file(), path, "missing (not a scene directory?)")
    try:
        size = path.stat().st_size
        _require(size <= MAX_DOCUMENT_BYTES, path, f"{size} bytes (at most {MAX_DOCUMENT_BYTES})")
        doc = loads(path.read_bytes(), max_bytes=MAX_DOCUMENT_BYTES, max_depth=MAX_DOCUMENT_DEPTH)
    except (OSError, JSONLimitError) as exc:
        raise RecordingError(f"{path}: not valid JSON ({exc})") from exc
    check_document(doc, path)
    return doc


def _is_int(value: Any) -> bool:
    return type(value) is int


def check_document(doc: Any, path: Path) -> None:
    """Raise :class:`RecordingError` unless ``doc`` has COCO's shape as this project writes it:
    ``images`` a list of objects with an integer ``id``, a relative ``file_name`` and a finite
    ``azimuth_deg``; ``annotations`` a list of objects with an integer ``image_id``."""
    _require(isinstance(doc, dict), path, "top level must be an object")
    images, annotations = doc.get("images", []), doc.get("annotations", [])
    _require(isinstance(images, list), path, "'images' must be a list")
    _require(isinstance(annotations, list), path, "'annotations' must be a list")
    for k, img in enumerate(images):
        where = f"images[{k}]"
        _require(isinstance(img, dict), path, f"{where} must be an object")
        for key in ("id", "file_name", "azimuth_deg"):
            _require(key in img, path, f"{where} lacks '{key}'")
        _require(_is_int(img["id"]), path, f"{where}.id must be an integer")
        name = img["file_name"]
        _require(isinstance(name, str) and 0 < len(name) <= 255, path, f"{where}.file_name bad")
        parts = Path(name).parts
        _require(
            not Path(name).is_absolute() and ".." not in parts and "\\" not in name,
            path,
            f"{where}.file_name {name!r} must be a path inside the scene directory",
        )
        az = img["azimuth_deg"]
        _require(type(az) in (int, float) and math.isfinite(az), path, f"{where}.azimuth_deg bad")
    for k, ann in enumerate(annotations):
        where = f"annotations[{k}]"
        _require(isinstance(ann, dict), path, f"{where} must be an object")
        _require(_is_int(ann.get("image_id")), path, f"{where}.image_id must be an integer")


def _read_view(directory: Path, name: str, where: str) -> np.ndarray:
    """A view's RGB pixels, after checking that its file lies inside ``directory`` (no link
    out) and that its size and pixel count, read from the header, are within bounds."""
    file = directory / name
    _require(file.is_file(), file, f"missing view ({where})")
    inside = file.resolve().is_relative_to(directory.resolve())
    _require(inside, file, f"resolves outside the scene directory ({where})")
    size = file.stat().st_size
    _require(size <= MAX_VIEW_BYTES, file, f"{size} bytes (at most {MAX_VIEW_BYTES}; {where})")
    try:
        with Image.open(file) as header:  # reads the header only
            width, height = header.size
    except (OSError, ValueError, Image.DecompressionBombError) as exc:
        raise RecordingError(f"{file}: unreadable image ({where}: {exc})") from exc
    pixels = width * height
    _require(pixels <= MAX_VIEW_PIXELS, file, f"{width}x{height} pixels is too large ({where})")
    bgr = cv2.imread(str(file), cv2.IMREAD_COLOR)
    _require(bgr is not None, file, f"unreadable image ({where})")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def unannotated(doc: dict[str, Any]) -> list[dict[str, Any]]:
    """The images of ``doc`` that still wait for the operator's answer."""
    return [img for img in doc.get("images", []) if img.get("annotated", True) is False]


def read_space(directory: Path, require_annotated: bool = True) -> ExplorationSpace:
    """Load a scene directory, validating it; raises :class:`RecordingError` on any fault.

    A view not yet annotated is refused unless ``require_annotated`` is False (then it reads as
    "no subject", which is only right for looking at the images, never for evaluation).
    """
    directory = Path(directory)
    path = directory / ANNOTATIONS
    doc = read_document(directory)
    images = doc.get("images")
    _require(
        isinstance(images, list) and len(images) > 0, path, "'images' must be a non-empty list"
    )
    by_id: dict[int, int] = {}
    views, azimuths, fractions = [], [], []
    size: tuple[int, int] | None = None
    for k, img in enumerate(images):
        where = f"images[{k}]"
        _require(img["id"] not in by_id, path, f"{where} repeats image id {img['id']}")
        az = img["azimuth_deg"]
        view = _read_view(directory, img["file_name"], where)
        h, w = view.shape[:2]
        if size is None:
            size = (h, w)
        file = directory / img["file_name"]
        _require((h, w) == size, file, f"is {w}x{h} but earlier views are {size[1]}x{size[0]}")
        vis = img.get("visible_fraction")
        _require(
            vis is None or (type(vis) in (int, float) and 0.0 <= vis <= 1.0),
            path,
            f"{where}.visible_fraction must be null or in [0, 1]",
        )
        _require(
            isinstance(img.get("annotated", True), bool), path, f"{where}.annotated not a boolean"
        )
        by_id[img["id"]] = k
        views.append(view)
        azimuths.append(float(az) % 360.0)
        fractions.append(math.nan if vis is None else float(vis))
    waiting = [str(img["file_name"]) for img in unannotated(doc)]
    _require(
        not require_annotated or not waiting,
        path,
        f"{len(waiting)} views not annotated yet ({', '.join(waiting[:5])}"
        f"{', ...' if len(waiting) > 5 else ''}): run `curiosity annotate {directory}`",
    )
    rounded = np.round(np.asarray(azimuths), 3)
    dupes = sorted({float(a) for a in rounded if (rounded == a).sum() > 1})
    _require(not dupes, path, f"duplicate azimuths {dupes}")
    assert size is not None
    boxes = np.full((len(images), 4), np.nan)
    for k, ann in enumerate(doc.get("annotations", [])):
        where = f"annotations[{k}]"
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


def set_annotation(
    directory: Path, image_id: int, box: np.ndarray | None, operator: str | None = None
) -> dict[str, Any]:
    """Record the operator's answer for one view of a scene directory; returns the document.

    ``box`` is xyxy pixels, or None for "the subject is not in this view". A box is validated
    against the image before anything is written, and the file is replaced atomically, so a bad
    answer or a crash never costs the answers already given.
    """
    directory = Path(directory)
    path = directory / ANNOTATIONS
    doc = read_document(directory)
    images = {img.get("id"): img for img in doc.get("images", []) if isinstance(img, dict)}
    _require(image_id in images, path, f"no image with id {image_id}")
    img = images[image_id]
    annotations = [a for a in doc.get("annotations", []) if a.get("image_id") != image_id]
    if box is not None:
        try:
            xyxy = validate_box(box, int(img["width"]), int(img["height"]))
        except (BoxError, KeyError, TypeError, ValueError) as exc:
            raise RecordingError(f"{path}: box for image {image_id} rejected: {exc}") from exc
        next_id = 1 + max((int(a.get("id", 0)) for a in doc.get("annotations", [])), default=0)
        annotations.append(coco_annotation(next_id, image_id, xyxy))
    img["annotated"] = True
    if operator is not None:
        img["annotated_by"] = operator
    doc["annotations"] = sorted(annotations, key=lambda a: a["image_id"])
    write_json_atomic(path, doc, indent=1)
    return doc
