"""A box tracker that carries an operator's label to the next views, so that a move the agent
makes after a label yields a free training event (the paper's tracker, with failure threshold
t_tr) instead of another question to the operator.

Three OpenCV trackers can follow the box (:attr:`TrackerConfig.kind`): KCF (a correlation
filter, fixed box size), CSRT (a discriminative correlation filter with spatial reliability and
a scale search) and NanoTrack v2 (a small Siamese network, ``cv2.TrackerNano``, whose two ONNX
files ship in ``trainee/weights/``). Measured on rendered orbits and a real photo ring
(docs/experiments/2026-12-18-trackers.md), the default is the one that keeps tracks longest at
the required label quality.

A tracker's own confidence does not say whether it is still on the subject: on a SITL survey
KCF reported a live track for 190 steps after drifting off it, and each step trained the
detector on the wrong box. So every box is checked before it is returned
(:mod:`trainee.track_checks`): the backend's own score, a cap on updates since the operator's
box, the box content's similarity to what the operator boxed, plausible scale and aspect
changes, no implausible jump, and most of the box inside the image. A failing check ends the
track; after a failure the tracker stays failed until :meth:`Tracker.init` is called again,
because a label the tracker lost once must come from the operator, not from a re-acquired
guess.

Details of the OpenCV 5.1 bindings that shape this wrapper:

* KCF's ``init`` does not train the correlation filter; the first ``update`` trains on whatever
  frame it gets, at the *initial* position, without searching. Left alone, every box then lags
  the object by its first frame's motion, so the KCF backend primes with one update on the
  initial view itself.
* Boxes are integer ``(x, y, w, h)``, so the wrapper keeps the operator's float box and moves
  (and, for CSRT and Nano, rescales) it by the backend's change since init; small boxes are
  tracked on an upscaled view, which gives sub-pixel steps and a template large enough to
  correlate.
* The trackers expect BGR (KCF's colour names index a BGR table); the views are RGB.

OpenCV runs its own thread pool; ``cv2.setNumThreads(1)`` made every tracker faster on this
project's machines, but it is process-wide, so the caller (the environment or the flight
runner) sets it, not this module.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from trainee import track_checks
from trainee.boxes import Box, validate_box

logger = logging.getLogger(__name__)

KINDS = ("kcf", "csrt", "nano")
WEIGHTS = Path(__file__).resolve().parent / "weights"
NANO_BACKBONE = WEIGHTS / "nanotrackv2_backbone_sim.onnx"
NANO_NECKHEAD = WEIGHTS / "nanotrackv2_head_sim.onnx"


@dataclass(frozen=True)
class TrackerConfig:
    """Settings of :class:`Tracker`; the defaults suit 128 px views with 8-128 px subjects.

    The measurements quoted are from ``scripts/measure_trackers.py`` (see
    docs/experiments/2026-12-18-trackers.md): tracks started at every labelled view of rendered
    orbits and of a real photo ring and followed view by view, 12 degrees apart.
    """

    kind: str = "nano"
    """Backend: ``kcf``, ``csrt`` or ``nano``. Nano with the checks below keeps 97% of its boxes
    at IoU > 0.5 on rendered orbits (96% on held-out seeds) for 5.7 views a track, and 100% on
    the real ring and its drone-scale copy for 28-29 (nearly every track reaches
    ``max_updates``), at 5 ms an update. KCF (1 ms) holds 3 views on renders and its fixed box
    keeps only 85-93% at IoU > 0.5 on the drone-scale ring, where the subject changes shape.
    CSRT (30-50 ms) grows its box off the subject: 54% unchecked, 81% checked on renders."""
    detect_thresh: float = 0.3
    """t_tr for KCF: its peak-response threshold for failure. On rendered orbits 0.2 kept a
    track for 3.9 views with 87% of its boxes at IoU > 0.5, 0.3 for 2.3 with 94%, 0.35 for 2.0
    with 96%; on synthetic scenes 0.05 kept "tracking" a flat occluder."""
    interp_factor: float = 0.075
    """KCF's model learning rate per update (OpenCV's default): higher adapts faster to a
    changing view but drifts onto occluders sooner."""
    psr_threshold: float = 0.035
    """t_tr for CSRT: the peak-to-sidelobe ratio below which an update fails (OpenCV's
    default)."""
    nano_min_score: float = 0.95
    """t_tr for Nano: the Siamese head's score below which an update fails. Nano's score stays
    near 0.99 on the subject (5th percentile 0.96) and falls only a little off it (median
    0.92): alone, 0.9 keeps 90% of render boxes at IoU > 0.5 and 0.98 keeps 97% but for only
    4.7 views a track; 0.95 with the appearance and shape checks keeps tracks longer at 97%."""
    nano_backbone: Path | None = None
    """Nano's backbone ONNX file; None: the shipped ``trainee/weights`` copy."""
    nano_neckhead: Path | None = None
    """Nano's neck-and-head ONNX file; None: the shipped ``trainee/weights`` copy."""
    min_box_size: float = 4.0
    """Pixels: a box whose shorter side is smaller is not tracked (init leaves the tracker
    inactive), and an update whose box clipped to the image is smaller fails. A few pixels
    carry no texture to correlate."""
    min_template_size: float = 16.0
    """Pixels: a box whose shorter side is smaller is tracked on a view upscaled by an integer
    factor until it reaches this size. Without it a 5 px box flips between two integer
    positions; upscaling also makes the box's motion sub-pixel."""
    max_upscale: int = 4
    """Cap on the upscaling factor, which costs roughly its square in KCF's and CSRT's update
    time (Nano resizes its crops to a fixed size, so only the resize costs)."""
    max_jump: float = 0.25
    """Largest move of the box centre in one update, as a fraction of the image's longer side;
    a bigger jump is a re-lock onto something else."""
    min_visible_fraction: float = 0.5
    """Smallest fraction of the box's area that must lie inside the image; below it the subject
    is leaving the view and the tracker would go on tracking the padded border."""
    max_updates: int = 30
    """Updates at a new view since the operator's box (every update, with ``count_stays``)
    after which the track ends: one lap of the orbit (a fresh operator box then costs one
    question per 30 free labels). The other checks already keep boxes after update 10 right
    (0-7% at IoU < 0.3, against 22% on renders and 75% in clutter for unchecked Nano), so the
    cap is a guard against drift they miss (the SITL case; stays update the tracker too) more
    than the main defence; a cap of 10 costs the ring two thirds of its free labels and
    improves no render share."""
    count_stays: bool = True
    """Whether an update on the view the track is already on (a stay, or the operator's own
    view) counts towards ``max_updates``. On (the default, the rule of every shipped table): a
    stay uses up the track like a move. Then an agent that stays on its box for a whole track
    carries it nowhere: run X4 on the real ring stayed 30 times and lost the track, where
    hist0.2 carried the same box 30 views round
    (docs/experiments/2026-12-24-stays-and-long-tracks.md). Off (run X5 trains with it): the
    cap is views moved since the operator's box, one lap however long the drone hovers, and
    every check still runs on every update."""
    appearance: str = "hist"
    """Appearance check (see :data:`trainee.track_checks.APPEARANCES`): ``hist``, a
    hue-saturation histogram, keeps tracks longest at a given share of good boxes; ``patch``
    (a grey 16 px patch) ends tracks after 2 views because the subject turns 12 degrees a
    view; ``hsv`` (with brightness bins) lost a subject darkened by 15%. About 0.05 ms."""
    min_appearance: float = 0.7
    """Smallest correlation of the box's histogram with the operator's box's. For unchecked Nano
    boxes in the first 10 updates on renders, at IoU > 0.5 the median is 0.99 (5th percentile
    0.80; 0.77 on the ring), at IoU < 0.3 the median is 0.08; a blanked-out subject 0.3-0.4.
    0.4 passed the tuning seeds (96.1%) but not held-out ones (94.4%); 0.7 passes both."""
    max_scale_step: float = 1.25
    """Largest change of the box's scale (square root of its area) or aspect in one update, as
    a ratio. A subject 12 degrees further round changes far less; a box that grows by a
    quarter has taken in background or another object."""
    max_scale_total: float = 2.0
    """Largest change of scale or aspect since the operator's box, as a ratio (a lap of the
    orbit turns a car from side-on to end-on: about 2x in aspect)."""
    part_min_score: float = 0.5
    """:meth:`Tracker.vet`: a detection at least this confident may end the track as a part of
    the subject (below it the detector's opinion counts for nothing)."""
    part_max_scale: float = 1.5
    """:meth:`Tracker.vet`: the track ends where a confident detection covers most of the
    tracked box (``part_cover``) and is more than this many times its scale (square root of
    area). That is a box the operator drew round the visible part of a half-hidden subject,
    carried onto views where the whole subject shows: trained on, it teaches the detector the
    part (a measured case: 6 px boxes on a 20 px subject took P from 0.99 to 0.03 in two
    rounds). ``inf`` turns the check off."""
    part_cover: float = 0.6
    """:meth:`Tracker.vet`: the share of the tracked box's area a detection must cover. Not 1:
    a detector's box is loose at the subject's edges, where a visible part often lies (on the
    real ring the base model's box leaves out a third of the dinosaur's upper left quarter)."""
    part_offset: float = 0.1
    """:meth:`Tracker.vet`: the detection's centre must also lie at least this share of its
    width or height (the larger) from the tracked box's centre. A part lies to one side of the
    whole (the occluded cases measured: 0.13-0.31); a detection that is only inflated round the
    same subject is centred on it (the base model's size prior, after 20 stays on the real
    ring at drone scale: 1.5-1.7x the operator's box, 0.04-0.05 off centre). Without it the
    check ended correct tracks there, and one box with 20-99 stays first ended at 0.91-0.93
    against 0.97-0.99 with it. 0 fires on any offset, as before this field."""

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {self.kind!r}")
        if not 0.0 <= self.detect_thresh <= 1.0:
            raise ValueError(f"detect_thresh must be in [0, 1], got {self.detect_thresh}")
        if not 0.0 < self.interp_factor <= 1.0:
            raise ValueError(f"interp_factor must be in (0, 1], got {self.interp_factor}")
        if not self.psr_threshold >= 0.0:
            raise ValueError(f"psr_threshold must be >= 0, got {self.psr_threshold}")
        if not 0.0 <= self.nano_min_score <= 1.0:
            raise ValueError(f"nano_min_score must be in [0, 1], got {self.nano_min_score}")
        if self.min_box_size < 1.0 or self.min_template_size < self.min_box_size:
            raise ValueError("need 1 <= min_box_size <= min_template_size")
        if self.max_upscale < 1:
            raise ValueError(f"max_upscale must be >= 1, got {self.max_upscale}")
        if self.max_jump <= 0.0 or not 0.0 < self.min_visible_fraction <= 1.0:
            raise ValueError("need max_jump > 0 and min_visible_fraction in (0, 1]")
        if self.max_updates < 1:
            raise ValueError(f"max_updates must be >= 1, got {self.max_updates}")
        if self.appearance not in track_checks.APPEARANCES:
            raise ValueError(
                f"appearance must be one of {track_checks.APPEARANCES}, got {self.appearance!r}"
            )
        if not -1.0 <= self.min_appearance <= 1.0:
            raise ValueError(f"min_appearance must be in [-1, 1], got {self.min_appearance}")
        if not 1.0 <= self.max_scale_step <= self.max_scale_total:
            raise ValueError("need 1 <= max_scale_step <= max_scale_total")
        if not 0.0 <= self.part_min_score <= 1.0 or not 0.0 < self.part_cover <= 1.0:
            raise ValueError("need part_min_score in [0, 1] and part_cover in (0, 1]")
        if not self.part_max_scale >= 1.0:
            raise ValueError(f"part_max_scale must be >= 1, got {self.part_max_scale}")
        if not 0.0 <= self.part_offset < 0.5:
            raise ValueError(f"part_offset must be in [0, 0.5), got {self.part_offset}")


class _Backend(Protocol):
    """One OpenCV tracker behind a common face: integer rects in, float rects out."""

    lost: str
    """The failure message for an update the backend itself reports as lost."""
    scales: bool
    """Whether the backend's box size means anything (see :meth:`Tracker._moved`)."""

    def init(self, image: np.ndarray, rect: tuple[int, int, int, int]) -> bool: ...

    def update(self, image: np.ndarray) -> tuple[bool, tuple[float, float, float, float]]: ...


class _Kcf:
    lost = "peak response below detect_thresh (occluded or lost)"
    scales = False
    """Whether the backend changes the box size. KCF does not, but clips its rect at the image
    edge, so only its top-left corner's move is used (the box leaves the image whole)."""

    def __init__(self, config: TrackerConfig) -> None:
        params = cv2.TrackerKCF_Params()
        params.detect_thresh = config.detect_thresh
        params.interp_factor = config.interp_factor
        self._t = cv2.TrackerKCF.create(params)

    def init(self, image: np.ndarray, rect: tuple[int, int, int, int]) -> bool:
        self._t.init(image, rect)
        # Prime: this update trains the filter on the initial view at the initial box (see the
        # module docstring); its answer is the initial box itself.
        ok, _ = self._t.update(image)
        return bool(ok)

    def update(self, image: np.ndarray) -> tuple[bool, tuple[float, float, float, float]]:
        ok, rect = self._t.update(image)
        return bool(ok), tuple(float(v) for v in rect)  # type: ignore[return-value]


class _Csrt(_Kcf):
    lost = "peak-to-sidelobe ratio below psr_threshold (occluded or lost)"
    scales = True

    def __init__(self, config: TrackerConfig) -> None:
        params = cv2.TrackerCSRT_Params()
        params.psr_threshold = config.psr_threshold
        self._t = cv2.TrackerCSRT.create(params)

    def init(self, image: np.ndarray, rect: tuple[int, int, int, int]) -> bool:
        self._t.init(image, rect)
        return True


class _Nano(_Kcf):
    lost = "score below nano_min_score (occluded or lost)"
    scales = True

    def __init__(self, config: TrackerConfig) -> None:
        params = cv2.TrackerNano_Params()
        params.backbone = str(_model_file(config.nano_backbone, NANO_BACKBONE))
        params.neckhead = str(_model_file(config.nano_neckhead, NANO_NECKHEAD))
        self._t = cv2.TrackerNano.create(params)
        self._min_score = config.nano_min_score
        self.score = 1.0

    def init(self, image: np.ndarray, rect: tuple[int, int, int, int]) -> bool:
        self._t.init(image, rect)
        self.score = 1.0
        return True

    def update(self, image: np.ndarray) -> tuple[bool, tuple[float, float, float, float]]:
        ok, rect = super().update(image)
        self.score = float(self._t.getTrackingScore())
        return ok and self.score >= self._min_score, rect


def _model_file(path: Path | None, default: Path) -> Path:
    """The ONNX file to load, which must exist: OpenCV's own error for a missing one is a
    parser trace that does not name the file."""
    path = Path(path) if path is not None else default
    if not path.is_file():
        raise FileNotFoundError(
            f"NanoTrack model file {path} not found (kind='nano' needs "
            f"{NANO_BACKBONE.name} and {NANO_NECKHEAD.name}; see trainee/weights/README.md)"
        )
    return path


_BACKENDS = {"kcf": _Kcf, "csrt": _Csrt, "nano": _Nano}


class Tracker:
    """Follows one box from view to view; see the module docstring for the failure rules.

    :meth:`update` returns ``None`` whenever no track is held: before the first :meth:`init`,
    after :meth:`reset`, after a failure, and after an init with a box too small to track. The
    environment calls it after every move whether or not a label exists, so "no box" is an
    ordinary answer, not an error.
    """

    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.config = config or TrackerConfig()
        if self.config.kind == "nano":  # fail at construction, not at the first label
            _model_file(self.config.nano_backbone, NANO_BACKBONE)
            _model_file(self.config.nano_neckhead, NANO_NECKHEAD)
        self._backend: _Backend | None = None
        self._nano: _Nano | None = None
        self._box: Box | None = None  # float box, unclipped, in view pixels
        self._box0: Box | None = None  # the validated init box
        self._rect0 = np.zeros(4)  # the backend's initial (x, y, w, h) in upscaled pixels
        self._look0: np.ndarray | None = None  # appearance of the operator's box
        self._updates = 0
        self._scale = 1
        self._shape: tuple[int, int] = (0, 0)
        self.failure: str | None = None
        """Why the last track ended, for logs; None while tracking or before any init."""
        self.last_similarity: float | None = None
        """Appearance similarity of the last checked box (for measurements and logs)."""
        self.last_score: float | None = None
        """The backend's own confidence in its last update (Nano's score; None otherwise)."""

    @property
    def box(self) -> Box | None:
        """The current box clipped to the image (a copy), or None when no track is held."""
        if self._box is None:
            return None
        h, w = self._shape
        return np.clip(self._box, 0.0, [w, h, w, h])

    @property
    def age(self) -> float:
        """Updates counted since the operator's box (see :attr:`TrackerConfig.count_stays`) as
        a share of ``max_updates``, so 1 at the last update the checks allow; 1 where no track
        is held. How close the track is to ending."""
        if not self.active:
            return 1.0
        return min(1.0, self._updates / self.config.max_updates)

    @property
    def active(self) -> bool:
        """Whether a track is held, i.e. whether :meth:`update` can return a box."""
        return self._backend is not None

    def reset(self) -> None:
        """Drop the track (a new episode, or a label the caller no longer trusts)."""
        self._drop()
        self.failure = None

    def init(self, view: np.ndarray, box: Box | list[float]) -> None:
        """Start tracking ``box`` in ``view``, replacing any earlier track.

        Raises :class:`trainee.boxes.BoxError` for a NaN, inverted, empty or off-image box and
        ``ValueError`` for a view that is not an (H, W, 3) uint8 image.
        """
        h, w = _check_view(view)
        valid = validate_box(box, w, h)
        self.reset()
        self._shape = (h, w)
        side = float(min(valid[2] - valid[0], valid[3] - valid[1]))
        if side < self.config.min_box_size:
            self.failure = f"box {valid.tolist()} is below min_box_size {self.config.min_box_size}"
            logger.debug("not tracking: %s", self.failure)
            return
        scale = min(self.config.max_upscale, math.ceil(self.config.min_template_size / side))
        self._scale = s = max(1, scale)
        x, y = round(valid[0] * s), round(valid[1] * s)
        rect = (x, y, max(1, round(valid[2] * s) - x), max(1, round(valid[3] * s) - y))
        if self.config.kind == "nano":
            # One network per Tracker: re-initialising it gives the same boxes as a fresh one
            # (checked) and skips reloading both ONNX files and OpenCV's warnings at each label.
            self._nano = self._nano or _Nano(self.config)
            backend: _Backend = self._nano
        else:
            backend = _BACKENDS[self.config.kind](self.config)
        if not backend.init(self._prepare(view), rect):
            self.failure = f"{self.config.kind} could not train on the initial view"
            logger.debug("not tracking: %s", self.failure)
            return
        self._backend = backend
        self._rect0 = np.array(rect, dtype=float)
        self._box0 = valid.copy()
        self._box = valid.copy()
        self._look0 = track_checks.describe(view, valid, self.config.appearance)
        self._updates = 0

    def update(self, view: np.ndarray, moved: bool = True) -> Box | None:
        """Follow the box into ``view``: the new box clipped to the image, or None on failure.

        ``view`` must have the shape of the view given to :meth:`init`; ``moved``: whether it
        is a new view, not a new frame of the one the track is on (see
        :attr:`TrackerConfig.count_stays`).
        """
        if self._backend is None or self._box is None or self._box0 is None:
            return None
        h, w = _check_view(view)
        if (h, w) != self._shape:
            raise ValueError(
                f"view is {w}x{h} but the track began on {self._shape[1]}x{self._shape[0]}"
            )
        cfg = self.config
        if moved or cfg.count_stays:
            self._updates += 1
        if self._updates > cfg.max_updates:
            return self._fail(f"max_updates ({cfg.max_updates}) since the operator's box")
        ok, rect = self._backend.update(self._prepare(view))
        self.last_score = getattr(self._backend, "score", None)
        if not ok:
            return self._fail(f"{cfg.kind}: {self._backend.lost}")
        new = self._moved(np.asarray(rect, dtype=float), self._backend.scales)
        reason = self._check(view, new)
        if reason is not None:
            return self._fail(reason)
        self._box = new
        return np.clip(new, 0.0, [w, h, w, h])

    def vet(self, boxes: np.ndarray, scores: np.ndarray) -> str | None:
        """End the track if the detector confidently sees much more of the subject than the
        tracked box holds (see :attr:`TrackerConfig.part_max_scale`); returns why, or None.

        ``boxes`` (K, 4) and ``scores`` (K,) are the detector's on the view the track is on.
        The tracker cannot tell this case itself: the part it follows stays alike from view to
        view while the rest of the subject comes out from behind the occluder.
        """
        if self._box is None:
            return None
        cfg = self.config
        reason = track_checks.part_of_detection(
            self.box,
            boxes,
            scores,
            cfg.part_min_score,
            cfg.part_cover,
            cfg.part_max_scale,
            cfg.part_offset,
        )
        if reason is not None:
            self._fail(reason)
        return reason

    def _moved(self, rect: np.ndarray, scales: bool) -> Box:
        """The operator's float box moved by the backend's centre shift and scaled by its size
        change since init, so rounding to integer rects does not accumulate (for a backend of
        fixed size, moved by its top-left corner's shift: see :class:`_Kcf`)."""
        r0, b0 = self._rect0, self._box0
        assert b0 is not None
        if not scales:
            return b0 + np.tile((rect[:2] - r0[:2]) / self._scale, 2)
        shift = ((rect[:2] + rect[2:] / 2) - (r0[:2] + r0[2:] / 2)) / self._scale
        size = (b0[2:] - b0[:2]) * (rect[2:] / r0[2:])
        centre = (b0[:2] + b0[2:]) / 2 + shift
        return np.concatenate([centre - size / 2, centre + size / 2])

    def _check(self, view: np.ndarray, new: Box) -> str | None:
        """Why ``new`` must not be handed out as a label (None: it passes every check)."""
        cfg, (h, w) = self.config, self._shape
        assert self._box is not None and self._box0 is not None
        jump = float(np.hypot(*((new[:2] + new[2:]) - (self._box[:2] + self._box[2:])) / 2.0))
        if jump > cfg.max_jump * max(h, w):
            return f"box jumped {jump:.1f} px in one view"
        clipped = np.clip(new, 0.0, [w, h, w, h])
        area = (new[2] - new[0]) * (new[3] - new[1])
        visible = (clipped[2] - clipped[0]) * (clipped[3] - clipped[1])
        if visible < cfg.min_visible_fraction * area:
            return f"only {visible / area:.0%} of the box is inside the image"
        if min(clipped[2] - clipped[0], clipped[3] - clipped[1]) < cfg.min_box_size:
            return "box clipped to the image is below min_box_size"
        reason = track_checks.shape_change(
            new, self._box, self._box0, cfg.max_scale_step, cfg.max_scale_total
        )
        if reason is not None:
            return reason
        look = track_checks.describe(view, clipped, cfg.appearance)
        self.last_similarity = track_checks.similarity(self._look0, look)
        if self.last_similarity < cfg.min_appearance:
            return (
                f"box content unlike the operator's box ({cfg.appearance} similarity "
                f"{self.last_similarity:.2f} < min_appearance {cfg.min_appearance})"
            )
        return None

    def _drop(self) -> None:
        self._backend = None
        self._box = None
        self._box0 = None
        self._look0 = None

    def _fail(self, reason: str) -> None:
        self.failure = reason
        logger.debug("track lost: %s", reason)
        self._drop()
        return None

    def _prepare(self, view: np.ndarray) -> np.ndarray:
        """RGB view -> the BGR (and, for small boxes, upscaled) image the backends expect."""
        image = cv2.cvtColor(view, cv2.COLOR_RGB2BGR)
        if self._scale > 1:
            image = cv2.resize(
                image, None, fx=self._scale, fy=self._scale, interpolation=cv2.INTER_LINEAR
            )
        return image


def _check_view(view: np.ndarray) -> tuple[int, int]:
    """(height, width) of an (H, W, 3) uint8 view; anything else is a caller's bug."""
    if not isinstance(view, np.ndarray) or view.ndim != 3 or view.shape[2] != 3:
        raise ValueError(f"view must be an (H, W, 3) array, got {getattr(view, 'shape', view)!r}")
    if view.dtype != np.uint8:
        raise ValueError(f"view must be uint8 RGB, got dtype {view.dtype}")
    return int(view.shape[0]), int(view.shape[1])
