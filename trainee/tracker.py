"""A box tracker that carries an operator's label to the next views, so that a move the agent
makes after a label yields a free training event (the paper's tracker, with failure threshold
t_tr) instead of another question to the operator.

It wraps OpenCV's KCF tracker (``cv2.TrackerKCF`` from opencv-contrib). KCF's ``detect_thresh``
is the peak correlation response below which an update reports failure: the paper's t_tr for
this tracker. Three details of the OpenCV 5.1 binding shape this wrapper:

* ``init`` does not train the correlation filter; the first ``update`` trains on whatever frame it
  gets, at the *initial* position, without searching. Left alone, every box then lags the object
  by its first frame's motion. :meth:`Tracker.init` therefore primes KCF with one update on the
  initial view itself.
* Boxes are integer ``(x, y, w, h)`` and KCF never changes the box size, so the wrapper keeps the
  operator's float box and moves it by KCF's displacement; small boxes are tracked on an
  upscaled view, which gives sub-pixel steps and a template large enough to correlate.
* KCF's colour-names features index a BGR lookup table; the project's views are RGB, so they are
  converted first.

KCF follows a box off the image edge and onto whatever the window now shows, so an update also
fails when most of the box has left the image or the box jumps implausibly far in one view.
After a failure the tracker stays failed until :meth:`Tracker.init` is called again: a label the
tracker lost once must come from the operator, not from a re-acquired guess.

OpenCV runs its own thread pool; ``cv2.setNumThreads(1)`` made every tracker faster on this
project's machines (REFERENCE), but it is process-wide, so the caller (the environment or the
flight runner) sets it, not this module.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np

from trainee.boxes import Box, validate_box

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrackerConfig:
    """Settings of :class:`Tracker`; the defaults suit 128 px views with 15-50 px subjects."""

    detect_thresh: float = 0.3
    """t_tr: KCF's peak-response threshold for failure. Measured on rendered orbits (12 scenes,
    tracks started at every other view and followed view by view, 12 degrees apart): 0.2 keeps
    a track for 3.9 views on average with 87% of its boxes at IoU > 0.5 with the truth, 0.3
    for 2.3 views with 94% (1% below 0.3), 0.35 for 2.0 with 96%. A conservative threshold, as
    the paper chose: a runaway track trains the detector on the wrong thing, while a lost track
    only costs a request. On synthetic scenes 0.05 kept "tracking" a flat occluder."""
    interp_factor: float = 0.075
    """KCF's model learning rate per update (OpenCV's default): higher adapts faster to a
    changing view but drifts onto occluders sooner."""
    min_box_size: float = 4.0
    """Pixels: a box whose shorter side is smaller is not tracked (init leaves the tracker
    inactive), and an update whose box clipped to the image is smaller fails. A few pixels
    carry no texture to correlate."""
    min_template_size: float = 16.0
    """Pixels: a box whose shorter side is smaller is tracked on a view upscaled by an integer
    factor until it reaches this size. Without it a 5 px box flips between two integer
    positions; upscaling also makes the box's motion sub-pixel."""
    max_upscale: int = 4
    """Cap on the upscaling factor, which costs roughly its square in update time."""
    max_jump: float = 0.25
    """Largest move of the box centre in one update, as a fraction of the image's longer side;
    a bigger jump is a re-lock onto something else. (KCF searches only 2.5x the box, so this
    mostly guards large boxes.)"""
    min_visible_fraction: float = 0.5
    """Smallest fraction of the box's area that must lie inside the image; below it the subject
    is leaving the view and KCF would go on tracking the padded border."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.detect_thresh <= 1.0:
            raise ValueError(f"detect_thresh must be in [0, 1], got {self.detect_thresh}")
        if not 0.0 < self.interp_factor <= 1.0:
            raise ValueError(f"interp_factor must be in (0, 1], got {self.interp_factor}")
        if self.min_box_size < 1.0 or self.min_template_size < self.min_box_size:
            raise ValueError("need 1 <= min_box_size <= min_template_size")
        if self.max_upscale < 1:
            raise ValueError(f"max_upscale must be >= 1, got {self.max_upscale}")
        if self.max_jump <= 0.0 or not 0.0 < self.min_visible_fraction <= 1.0:
            raise ValueError("need max_jump > 0 and min_visible_fraction in (0, 1]")


class Tracker:
    """Follows one box from view to view; see the module docstring for the failure rules.

    :meth:`update` returns ``None`` whenever no track is held: before the first :meth:`init`,
    after :meth:`reset`, after a failure, and after an init with a box too small to track. The
    environment calls it after every move whether or not a label exists, so "no box" is an
    ordinary answer, not an error.
    """

    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.config = config or TrackerConfig()
        self._kcf: cv2.TrackerKCF | None = None
        self._box: Box | None = None  # float box, unclipped, in view pixels
        self._rect0: tuple[int, int] = (0, 0)  # KCF's initial (x, y) in upscaled pixels
        self._box0: Box | None = None  # the validated init box; update adds KCF's shift to it
        self._scale = 1
        self._shape: tuple[int, int] = (0, 0)
        self.failure: str | None = None
        """Why the last track ended, for logs; None while tracking or before any init."""

    @property
    def box(self) -> Box | None:
        """The current box clipped to the image (a copy), or None when no track is held."""
        if self._box is None:
            return None
        h, w = self._shape
        return np.clip(self._box, 0.0, [w, h, w, h])

    @property
    def active(self) -> bool:
        """Whether a track is held, i.e. whether :meth:`update` can return a box."""
        return self._kcf is not None

    def reset(self) -> None:
        """Drop the track (a new episode, or a label the caller no longer trusts)."""
        self._kcf = None
        self._box = None
        self._box0 = None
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
        self._scale = max(1, scale)

        s = self._scale
        x, y = round(valid[0] * s), round(valid[1] * s)
        rect = (x, y, max(1, round(valid[2] * s) - x), max(1, round(valid[3] * s) - y))
        params = cv2.TrackerKCF_Params()
        params.detect_thresh = self.config.detect_thresh
        params.interp_factor = self.config.interp_factor
        kcf = cv2.TrackerKCF.create(params)
        image = self._prepare(view)
        kcf.init(image, rect)
        # Prime: this update trains the filter on the initial view at the initial box (see the
        # module docstring); its answer is the initial box itself.
        ok, _ = kcf.update(image)
        if not ok:
            self.failure = "KCF could not train on the initial view"
            logger.debug("not tracking: %s", self.failure)
            return
        self._kcf = kcf
        self._rect0 = (x, y)
        self._box0 = valid.copy()
        self._box = valid.copy()

    def update(self, view: np.ndarray) -> Box | None:
        """Follow the box into ``view``: the new box clipped to the image, or None on failure.

        ``view`` must have the shape of the view given to :meth:`init`.
        """
        if self._kcf is None or self._box is None or self._box0 is None:
            return None
        h, w = _check_view(view)
        if (h, w) != self._shape:
            raise ValueError(
                f"view is {w}x{h} but the track began on {self._shape[1]}x{self._shape[0]}"
            )
        ok, rect = self._kcf.update(self._prepare(view))
        if not ok:
            return self._fail("peak response below detect_thresh (occluded or lost)")
        shift = np.array([rect[0] - self._rect0[0], rect[1] - self._rect0[1]]) / self._scale
        new = self._box0 + np.tile(shift, 2)

        jump = float(np.hypot(*((new[:2] + new[2:]) - (self._box[:2] + self._box[2:])) / 2.0))
        if jump > self.config.max_jump * max(h, w):
            return self._fail(f"box jumped {jump:.1f} px in one view")
        clipped = np.clip(new, 0.0, [w, h, w, h])
        area = (new[2] - new[0]) * (new[3] - new[1])
        visible = (clipped[2] - clipped[0]) * (clipped[3] - clipped[1])
        if visible < self.config.min_visible_fraction * area:
            return self._fail(f"only {visible / area:.0%} of the box is inside the image")
        if min(clipped[2] - clipped[0], clipped[3] - clipped[1]) < self.config.min_box_size:
            return self._fail("box clipped to the image is below min_box_size")
        self._box = new
        return clipped

    def _fail(self, reason: str) -> None:
        self.failure = reason
        logger.debug("track lost: %s", reason)
        self._kcf = None
        self._box = None
        self._box0 = None
        return None

    def _prepare(self, view: np.ndarray) -> np.ndarray:
        """RGB view -> the BGR (and, for small boxes, upscaled) image KCF expects."""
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
