"""A durable log of the operator's answers: what a human labelled in flight must survive a crash.

Each label costs the operator's attention (the resource the curiosity policy economises), so an
accepted answer is written to disk as it arrives, in an order that makes a kill at any instant
harmless. The frame stored is the camera's native frame, the one the operator was shown, and
the box is in its pixels (the trainee's square view of it, :func:`orbit.space.trainee_view`, is
derived and can be derived again)::

    DIR/annotations/images/<step>_<request_id>.png   1. the frame, written to a temp file, fsynced,
                                                        renamed into place
    DIR/annotations/answers.jsonl                    2. one JSON line, flushed and fsynced: the
                                                        commit point; an answer is "accepted" once
                                                        its line is on disk
    DIR/annotations/annotations.json                 3. COCO (as orbit/coco.py writes scenes),
                                                        rewritten atomically (temp, fsync, rename)

A kill between 2 and 3 leaves annotations.json one answer behind; :meth:`AnnotationLog.recover`
(called when a log is opened) rebuilds it from answers.jsonl, whose torn last line, if a kill
cut one, is dropped: that answer had not been accepted. The image of every line exists because
it was written first. DIR/annotations can be read as a scene directory (images relative to it),
except that a view asked twice repeats an azimuth, which :func:`orbit.coco.read_space` refuses.
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from flight.operator import OperatorAnswer
from orbit.coco import coco_of_boxes
from orbit.durable import append_line, write_atomic
from orbit.jpeg import encode_image
from trainee.boxes import validate_box, xywh_to_xyxy

log = logging.getLogger(__name__)

SUBDIR = "annotations"
ANSWERS = "answers.jsonl"
ANNOTATIONS = "annotations.json"
IMAGE_DIR = "images"


class AnnotationLog:
    """Append-only store of accepted operator answers under ``directory/annotations``.

    Opening an existing log recovers it, so a restarted flight continues where it was killed.
    :attr:`entries` holds the answers' records (the JSON lines) in arrival order.
    """

    def __init__(self, directory: Path | str, *, image_format: str = "png", info: Any = None):
        if image_format not in ("png", "jpg"):
            raise ValueError(f"image_format must be 'png' or 'jpg', got {image_format!r}")
        self.root = Path(directory) / SUBDIR
        self.image_format = image_format
        self.info: dict[str, Any] = dict(info or {})
        (self.root / IMAGE_DIR).mkdir(parents=True, exist_ok=True)
        self.answers_path = self.root / ANSWERS
        self.annotations_path = self.root / ANNOTATIONS
        self.entries: list[dict[str, Any]] = []
        self.recover()

    def __len__(self) -> int:
        return len(self.entries)

    def record(
        self,
        answer: OperatorAnswer,
        image_rgb: np.ndarray,
        *,
        trainee: dict[str, Any] | None = None,
    ) -> dict[str, Any]:
        """Store one accepted answer and the frame it answers; returns its JSON record.

        ``image_rgb`` is the frame the operator was shown (the camera's native frame) and the
        answer's box is in its pixels: both are kept as they are, never downsampled, so the
        human's label outlives any choice of trainee resolution. ``trainee`` (``size``, ``box``:
        the box on the trainee's square view, :func:`orbit.space.trainee_view`, None if the
        crop cut it) is kept alongside as ``trainee_size`` and ``trainee_box``, for audit.
        When this returns, the answer is on disk (image, answers.jsonl line, annotations.json).
        """
        image = np.asarray(image_rgb)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"image must be HxWx3 uint8 RGB, got {image.dtype} {image.shape}")
        height, width = image.shape[:2]
        if answer.width and (answer.width, answer.height) != (width, height):
            raise ValueError(
                f"answer is for a {answer.width}x{answer.height} image, frame is {width}x{height}"
            )
        box = None
        if answer.visible:
            if answer.box is None:
                raise ValueError("a visible answer needs a box")
            box = [round(float(v), 3) for v in validate_box(answer.box, width, height)]
        name = f"{IMAGE_DIR}/{int(answer.step)}_{answer.request_id}.{self.image_format}"
        write_atomic(self.root / name, encode_image(image, self.image_format))  # 1. the view
        entry = {
            "version": 1,
            "request_id": answer.request_id,
            "step": int(answer.step),
            "frame_id": int(answer.frame_id),
            "azimuth_deg": float(answer.azimuth_deg),
            "visible": bool(answer.visible),
            "box": box,
            "latency_s": round(float(answer.latency_s), 6),
            "operator": answer.operator,
            "file_name": name,
            "width": int(width),
            "height": int(height),
            "recorded_at": time.time(),
        }
        if trainee is not None:
            view_box = trainee.get("box")
            entry["trainee_size"] = int(trainee["size"])
            entry["trainee_box"] = (
                None if view_box is None else [round(float(v), 3) for v in view_box]
            )
        self._append_line(entry)  # 2. the commit point
        self.entries.append(entry)
        self._write_coco()  # 3. the derived COCO file
        return entry

    def _append_line(self, entry: dict[str, Any]) -> None:
        append_line(self.answers_path, json.dumps(entry, allow_nan=False))

    def coco_document(self) -> dict[str, Any]:
        """COCO of all entries: one image per answer, a "subject" box for each visible one."""
        images, boxes = [], []
        for k, entry in enumerate(self.entries):
            images.append(
                {
                    "id": k + 1,
                    "file_name": entry["file_name"],
                    "width": entry["width"],
                    "height": entry["height"],
                    "azimuth_deg": entry["azimuth_deg"],
                    "visible_fraction": None,
                    "step": entry["step"],
                    "frame_id": entry["frame_id"],
                    "request_id": entry["request_id"],
                }
            )
            if entry["visible"]:
                boxes.append((k + 1, np.asarray(entry["box"])))
        return coco_of_boxes("Curiosity operator annotations", self.info, images, boxes)

    def _write_coco(self) -> None:
        data = json.dumps(self.coco_document(), indent=1, allow_nan=False).encode()
        write_atomic(self.annotations_path, data)

    def _read_lines(self) -> list[dict[str, Any]]:
        """Entries of answers.jsonl; a torn final line is cut off the file, a bad one skipped."""
        if not self.answers_path.exists():
            return []
        raw = self.answers_path.read_bytes()
        complete = raw[: raw.rfind(b"\n") + 1]
        if len(complete) != len(raw):
            log.warning(
                "%s: dropping a torn last line (%d bytes)",
                self.answers_path,
                len(raw) - len(complete),
            )
            with self.answers_path.open("r+b") as f:
                f.truncate(len(complete))
                f.flush()
                os.fsync(f.fileno())
        entries = []
        for n, line in enumerate(complete.decode("utf-8", errors="replace").splitlines(), 1):
            if not line.strip():
                continue
            try:
                entry = json.loads(line)
                if entry["visible"]:
                    validate_box(entry["box"], entry["width"], entry["height"])
                if not (self.root / entry["file_name"]).is_file():
                    raise FileNotFoundError(entry["file_name"])
            except (ValueError, KeyError, TypeError, FileNotFoundError) as exc:
                log.error("%s line %d unusable, skipped: %s", self.answers_path, n, exc)
                continue
            entries.append(entry)
        return entries

    def recover(self) -> int:
        """Reload answers.jsonl and rewrite annotations.json from it; returns the answer count.

        Also removes temp files a kill left behind.
        """
        for tmp in [*self.root.glob("*.tmp"), *(self.root / IMAGE_DIR).glob("*.tmp")]:
            tmp.unlink(missing_ok=True)
        self.entries = self._read_lines()
        if self.entries or self.annotations_path.exists():
            self._write_coco()
        return len(self.entries)

    def boxes(self) -> list[tuple[str, np.ndarray | None]]:
        """(image path, box or None) for every entry, as a trainee would consume them."""
        doc = self.coco_document()
        by_image = {a["image_id"]: xywh_to_xyxy(a["bbox"]) for a in doc["annotations"]}
        return [
            (str(self.root / img["file_name"]), by_image.get(img["id"])) for img in doc["images"]
        ]
