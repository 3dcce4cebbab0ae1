"""Every Rerun call the flight runner makes: one recording per mission, DIR/flight.rrd.

Keeping the calls here means the rest of the flight code never depends on Rerun's API, which
changes between releases (this module is written against rerun-sdk 0.41), and every function takes
the recording explicitly, so nothing relies on Rerun's global or thread-local default stream.

Every entry is on two timelines: ``step`` (the agent's step, the natural axis to scrub) and
``wall`` (the laptop's clock, to line the recording up with logs and telemetry).

Entity layout (the blueprint below is built on it):

- ``camera/image`` the JPEG as received; ``camera/image/{truth,track,detections}`` its boxes;
- ``world/vehicle`` the vehicle pose (Transform3D; a static body and nose arrow beneath it),
  ``world/trail`` one point per step (the 3D view shows all steps up to the cursor),
  ``world/orbit`` and ``world/subject`` static;
- ``events`` actions and operator events (TextLog); ``metrics/<name>`` scalars.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from trainee.detector import Detections

log = logging.getLogger(__name__)

STEP, WALL = "step", "wall"
IMAGE = "camera/image"
TRUTH, TRACK, DETECTIONS = f"{IMAGE}/truth", f"{IMAGE}/track", f"{IMAGE}/detections"
VEHICLE, TRAIL, ORBIT, SUBJECT = "world/vehicle", "world/trail", "world/orbit", "world/subject"
EVENTS, METRICS = "events", "metrics"

TRUTH_COLOUR = (40, 220, 60)
TRACK_COLOUR = (255, 200, 0)
DETECTION_COLOUR = (255, 60, 200)
_LEVELS = {"WARNING": "WARN", "FATAL": "CRITICAL"}

Box = Sequence[float] | np.ndarray
"""x0 y0 x1 y1 in pixels."""


def blueprint() -> rrb.Blueprint:
    """Camera with boxes and the event log on the left; orbit in 3D and the metrics right.

    The scalar ``interactions`` (a count; also anything under ``metrics/interactions/``) gets
    its own plot; everything else under
    ``metrics/`` (confidences, AP: values in [0, 1]) shares the other.
    """
    # Trail: every step up to the cursor (the vehicle's transform is still the cursor's).
    history = [
        rrb.VisibleTimeRange(
            timeline,
            start=rrb.TimeRangeBoundary.infinite(),
            end=rrb.TimeRangeBoundary.cursor_relative(),
        )
        for timeline in (STEP, WALL)
    ]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(origin="camera", name="Camera"),
                rrb.TextLogView(origin=EVENTS, name="Events"),
                row_shares=[3, 2],
            ),
            rrb.Vertical(
                rrb.Spatial3DView(
                    origin="world",
                    name="Orbit",
                    time_ranges=history,
                    eye_controls=rrb.EyeControls3D(
                        position=[60.0, -100.0, 110.0],
                        look_target=[0.0, 0.0, 0.0],
                        eye_up=[0, 0, 1],
                    ),
                ),
                rrb.TimeSeriesView(
                    origin=METRICS,
                    contents=[
                        "+ $origin/**",
                        "- $origin/interactions",
                        "- $origin/interactions/**",
                    ],
                    name="Confidence, AP",
                ),
                rrb.TimeSeriesView(
                    origin=METRICS,
                    contents=["+ $origin/interactions", "+ $origin/interactions/**"],
                    name="Interactions",
                ),
                row_shares=[3, 2, 1],
            ),
            column_shares=[1, 1],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=STEP, play_state="following"),
    )


def open_recording(
    directory: str | Path, mission_id: str, name: str = "flight.rrd"
) -> rr.RecordingStream:
    """A recording of mission ``mission_id`` saved to ``directory/name`` (created).

    ``mission_id`` becomes the recording id, so recordings of the same mission merge in the viewer.
    """
    path = Path(directory)
    path.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("curiosity", recording_id=mission_id)
    rec.save(path / name, default_blueprint=blueprint())
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)  # ENU: x east, z up
    rec.log(
        f"{VEHICLE}/body",
        rr.Boxes3D(half_sizes=[[0.6, 0.6, 0.15]], colors=[(200, 200, 200)]),
        static=True,
    )
    rec.log(
        f"{VEHICLE}/nose",
        rr.Arrows3D(vectors=[[4.0, 0.0, 0.0]], colors=[(255, 80, 80)]),
        static=True,
    )
    log.info("recording mission %s to %s", mission_id, path / name)
    return rec


def close_recording(rec: rr.RecordingStream) -> None:
    """Flush and close the file; it gets its footer, so readers need no whole-file scan."""
    rec.flush()
    rec.disconnect()


def _at(rec: rr.RecordingStream, step: int, wall_time: float | None) -> None:
    rec.set_time(STEP, sequence=int(step))
    rec.set_time(WALL, timestamp=time.time() if wall_time is None else float(wall_time))


def _boxes(boxes: np.ndarray, colour: tuple[int, int, int], labels: list[str]) -> rr.Boxes2D:
    """Boxes2D from (n, 4) x0 y0 x1 y1; an empty batch clears the previous step's boxes."""
    return rr.Boxes2D(
        array=np.asarray(boxes, dtype=np.float32).reshape(-1, 4),
        array_format=rr.Box2DFormat.XYXY,
        colors=[colour] * len(labels),
        labels=labels,
        show_labels=True,
    )


def _clip(boxes: np.ndarray, width: int, height: int) -> np.ndarray:
    out = np.asarray(boxes, dtype=np.float64).reshape(-1, 4).copy()
    out[:, 0::2] = out[:, 0::2].clip(0, width)
    out[:, 1::2] = out[:, 1::2].clip(0, height)
    return out


def log_frame(
    rec: rr.RecordingStream,
    step: int,
    wall_time: float,
    jpeg_bytes: bytes,
    width: int,
    height: int,
    gt_box: Box | None,
    tracked_box: Box | None,
    detections: Detections | None,
) -> None:
    """The frame the agent acted on, with the truth (if known), the track and the detections.

    Boxes are clipped to the ``width`` x ``height`` image. Every box entity is logged at every
    step (empty when absent) so that no box from an earlier frame lingers on this one.
    """
    _at(rec, step, wall_time)
    rec.log(IMAGE, rr.EncodedImage(contents=jpeg_bytes, media_type="image/jpeg"))
    one = {"truth": gt_box, "track": tracked_box}
    for path, colour, name in ((TRUTH, TRUTH_COLOUR, "truth"), (TRACK, TRACK_COLOUR, "track")):
        box = one[name]
        boxes = np.zeros((0, 4)) if box is None else _clip(np.asarray(box), width, height)
        rec.log(path, _boxes(boxes, colour, [name] * len(boxes)))
    det = Detections.empty() if detections is None else detections
    labels = [f"{s:.2f}" for s in det.scores]
    rec.log(DETECTIONS, _boxes(_clip(det.boxes, width, height), DETECTION_COLOUR, labels))


def log_vehicle(
    rec: rr.RecordingStream,
    step: int,
    enu_xyz: Sequence[float] | np.ndarray,
    yaw_deg: float,
    *,
    wall_time: float | None = None,
) -> None:
    """Vehicle pose (ENU m, compass heading) and a trail point."""
    _at(rec, step, wall_time)
    xyz = [float(v) for v in enu_xyz]
    # Compass heading (0 north, clockwise) -> rotation about up from east, counter-clockwise.
    angle = math.radians(90.0 - yaw_deg)
    rec.log(
        VEHICLE,
        rr.Transform3D(
            translation=xyz, rotation=rr.RotationAxisAngle(axis=[0, 0, 1], radians=angle)
        ),
    )
    rec.log(TRAIL, rr.Points3D([xyz], radii=0.8, colors=[(120, 170, 255)]))


def log_orbit(
    rec: rr.RecordingStream,
    ring_points_enu: Sequence[Sequence[float]] | np.ndarray,
    subject_enu: Sequence[float] | np.ndarray,
) -> None:
    """The planned orbit (closed ring through the view positions) and the subject, static."""
    ring = np.asarray(ring_points_enu, dtype=np.float64).reshape(-1, 3)
    rec.log(
        ORBIT,
        rr.LineStrips3D([np.vstack([ring, ring[:1]])], radii=0.15, colors=[(160, 160, 160)]),
        static=True,
    )
    rec.log(f"{ORBIT}/views", rr.Points3D(ring, radii=0.3, colors=[(160, 160, 160)]), static=True)
    rec.log(
        SUBJECT,
        rr.Points3D(
            [[float(v) for v in subject_enu]], radii=2.0, colors=[TRUTH_COLOUR], labels=["subject"]
        ),
        static=True,
    )


def log_event(
    rec: rr.RecordingStream,
    step: int,
    text: str,
    level: str = "INFO",
    *,
    wall_time: float | None = None,
) -> None:
    """An action or operator event; ``level`` is a TextLog level or a logging level name."""
    _at(rec, step, wall_time)
    level = level.upper()
    rec.log(EVENTS, rr.TextLog(text, level=_LEVELS.get(level, level)))


def log_scalars(
    rec: rr.RecordingStream, step: int, *, wall_time: float | None = None, **values: float
) -> None:
    """One point per value on ``metrics/<name>`` (e.g. interactions=3, confidence=0.7, ap=0.4)."""
    _at(rec, step, wall_time)
    for name, value in values.items():
        rec.log(f"{METRICS}/{name}", rr.Scalars(float(value)))
