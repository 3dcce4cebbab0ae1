"""Training-time augmentation shared by every online detector.

A training round sees one view, so the detector must be told that the subject looks the same
mirrored, a little nearer or farther, a little off-centre and under other light; otherwise it
memorises one image. Flip, scale and translation are composed into a single affine matrix so the
image is resampled once and the box is moved by exactly the same transform. The geometric and
photometric parts are exposed separately because a detector that caches backbone features can
warp its images once per episode and reuse them.

Coordinates are continuous pixel coordinates: pixel ``(i, j)`` covers ``[j, j+1) x [i, i+1)``,
so a box ``(0, 0, W, H)`` is the whole image and a horizontal flip maps ``x`` to ``W - x``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class AugmentConfig:
    """How strongly each augmentation perturbs a view; the defaults suit a 128-300 px view."""

    flip_probability: float = 0.5
    """Chance of a horizontal mirror; orbiting views see both sides of the subject anyway."""
    scale_range: tuple[float, float] = (0.8, 1.2)
    """Zoom factor range; above 1 crops in (subject larger), below 1 zooms out (mean border)."""
    translate_fraction: float = 0.1
    """Largest shift along each axis, as a fraction of that image side."""
    brightness: float = 0.2
    """Pixel values are multiplied by a factor drawn from ``[1 - b, 1 + b]``."""
    contrast: float = 0.2
    """Deviation from the mean grey level is scaled by a factor from ``[1 - c, 1 + c]``."""
    saturation: float = 0.2
    """Deviation from each pixel's grey value is scaled by a factor from ``[1 - s, 1 + s]``."""
    hue: float = 0.02
    """Largest hue rotation as a fraction of the colour circle (torchvision's convention)."""
    min_box_fraction: float = 0.5
    """If less of the box's area than this survives the crop, the copy is labelled "no subject":
    a sliver of the subject is neither a fair positive nor a fair negative, so it becomes a
    negative only when most of it is gone."""

    def __post_init__(self) -> None:
        lo, hi = self.scale_range
        if not 0.0 <= self.flip_probability <= 1.0:
            raise ValueError(f"flip_probability must be in [0, 1], got {self.flip_probability}")
        if not 0.0 < lo <= hi:
            raise ValueError(f"scale_range must satisfy 0 < low <= high, got {self.scale_range}")
        if not 0.0 <= self.translate_fraction < 1.0:
            raise ValueError(f"translate_fraction must be in [0, 1), got {self.translate_fraction}")
        for name in ("brightness", "contrast", "saturation"):
            value = getattr(self, name)
            if not 0.0 <= value < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {value}")
        if not 0.0 <= self.hue <= 0.5:
            raise ValueError(f"hue must be in [0, 0.5], got {self.hue}")
        if not 0.0 <= self.min_box_fraction <= 1.0:
            raise ValueError(f"min_box_fraction must be in [0, 1], got {self.min_box_fraction}")


IDENTITY = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
"""The affine matrix that leaves an image and its box unchanged."""


def random_affine(
    rng: np.random.Generator, config: AugmentConfig, size: tuple[int, int]
) -> np.ndarray:
    """A random flip + scale + translation as a 2x3 matrix in continuous pixel coordinates.

    ``size`` is ``(height, width)``, as in ``image.shape[:2]``. The zoom is about the image
    centre so that a centred subject stays in view at every scale.
    """
    height, width = size
    cx, cy = width / 2.0, height / 2.0
    flip = -1.0 if rng.random() < config.flip_probability else 1.0
    scale = float(rng.uniform(*config.scale_range))
    tx = float(rng.uniform(-config.translate_fraction, config.translate_fraction)) * width
    ty = float(rng.uniform(-config.translate_fraction, config.translate_fraction)) * height
    # x' = scale * flip * (x - cx) + cx + tx, and likewise for y without the flip.
    return np.array(
        [
            [scale * flip, 0.0, cx + tx - scale * flip * cx],
            [0.0, scale, cy + ty - scale * cy],
        ]
    )


def opencv_matrix(matrix: np.ndarray) -> np.ndarray:
    """A 2x3 affine matrix in this module's continuous coordinates as ``cv2.warpAffine`` takes
    it: OpenCV puts pixel centres at integer coordinates, ours are at half-integers."""
    pixel = np.asarray(matrix, dtype=np.float64).copy()
    pixel[:, 2] += pixel[:, :2] @ np.array([0.5, 0.5]) - 0.5
    return pixel


def apply_affine(image: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """Warp ``image`` by ``matrix`` (continuous coordinates), keeping its shape.

    Uncovered pixels take the image's mean colour rather than a reflection, because a reflected
    border can contain a mirrored, unlabelled copy of the subject that would be trained as
    background.
    """
    height, width = image.shape[:2]
    if np.array_equal(matrix, IDENTITY):
        return image.copy()
    border = tuple(float(v) for v in image.reshape(-1, image.shape[-1]).mean(axis=0))
    return cv2.warpAffine(
        image,
        opencv_matrix(matrix),
        (width, height),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=border,
    )


def transform_box(
    box: np.ndarray | None,
    matrix: np.ndarray,
    size: tuple[int, int],
    min_box_fraction: float = 0.5,
) -> np.ndarray | None:
    """Move ``box`` by ``matrix`` and clip it to an image of ``size`` ``(height, width)``.

    Returns None (no subject) when the box was None, when less than ``min_box_fraction`` of its
    transformed area lies inside the image, or when less than a pixel of it is left on either
    axis, since a detector cannot learn from a subject it cannot see.
    """
    if box is None:
        return None
    height, width = size
    x0, y0, x1, y1 = (float(v) for v in np.asarray(box, dtype=np.float64).reshape(4))
    corners = np.array([[x0, y0, 1.0], [x1, y0, 1.0], [x0, y1, 1.0], [x1, y1, 1.0]])
    moved = corners @ np.asarray(matrix, dtype=np.float64).T
    nx0, ny0 = moved.min(axis=0)
    nx1, ny1 = moved.max(axis=0)
    area = (nx1 - nx0) * (ny1 - ny0)
    cx0, cy0 = max(nx0, 0.0), max(ny0, 0.0)
    cx1, cy1 = min(nx1, float(width)), min(ny1, float(height))
    if cx1 - cx0 < 1.0 or cy1 - cy0 < 1.0 or area <= 0.0:
        return None
    if (cx1 - cx0) * (cy1 - cy0) < min_box_fraction * area:
        return None
    return np.array([cx0, cy0, cx1, cy1])


def colour_jitter(image: np.ndarray, rng: np.random.Generator, config: AugmentConfig) -> np.ndarray:
    """Random brightness, contrast, saturation and hue, in a fixed order so a seed reproduces it.

    Flight light changes with sun angle and camera exposure as the drone circles; jitter keeps
    the detector from keying on one exposure.
    """
    brightness = rng.uniform(1.0 - config.brightness, 1.0 + config.brightness)
    contrast = rng.uniform(1.0 - config.contrast, 1.0 + config.contrast)
    saturation = rng.uniform(1.0 - config.saturation, 1.0 + config.saturation)
    hue = rng.uniform(-config.hue, config.hue)
    out = image.astype(np.float32) * np.float32(brightness / 255.0)
    np.clip(out, 0.0, 1.0, out=out)
    grey_weights = np.array([0.299, 0.587, 0.114], dtype=np.float32)
    mean_grey = float((out @ grey_weights).mean())
    out = (out - mean_grey) * np.float32(contrast) + np.float32(mean_grey)
    np.clip(out, 0.0, 1.0, out=out)
    grey = (out @ grey_weights)[..., None]
    out = (out - grey) * np.float32(saturation) + grey
    np.clip(out, 0.0, 1.0, out=out)
    if hue != 0.0:
        hsv = cv2.cvtColor(out, cv2.COLOR_RGB2HSV)  # float input: hue in degrees [0, 360)
        hsv[..., 0] = np.mod(hsv[..., 0] + np.float32(hue * 360.0), 360.0)
        out = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    return np.clip(np.rint(out * 255.0), 0, 255).astype(np.uint8)


def augment(
    image: np.ndarray,
    box: np.ndarray | None,
    rng: np.random.Generator,
    config: AugmentConfig,
) -> tuple[np.ndarray, np.ndarray | None]:
    """One augmented copy of an (H, W, 3) uint8 RGB ``image`` and its xyxy ``box`` (or None)."""
    _check_image(image)
    size = (image.shape[0], image.shape[1])
    matrix = random_affine(rng, config, size)
    warped = apply_affine(image, matrix)
    moved = transform_box(box, matrix, size, config.min_box_fraction)
    return colour_jitter(warped, rng, config), moved


def augment_batch(
    image: np.ndarray,
    box: np.ndarray | None,
    n: int,
    rng: np.random.Generator,
    config: AugmentConfig,
    include_original: bool = True,
) -> tuple[np.ndarray, list[np.ndarray | None]]:
    """``n`` images (n, H, W, 3) and their boxes for one training round.

    With ``include_original`` the first element is the untouched view, so the operator's exact
    label is always in the batch and augmentation can only add to it.
    """
    _check_image(image)
    if n < 1:
        raise ValueError(f"n must be at least 1, got {n}")
    original_box = None if box is None else np.asarray(box, dtype=np.float64).reshape(4).copy()
    images = np.empty((n, *image.shape), dtype=np.uint8)
    boxes: list[np.ndarray | None] = []
    start = 0
    if include_original:
        images[0] = image
        boxes.append(original_box)
        start = 1
    for i in range(start, n):
        images[i], moved = augment(image, original_box, rng, config)
        boxes.append(moved)
    return images, boxes


def _check_image(image: np.ndarray) -> None:
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(
            f"expected an (H, W, 3) uint8 RGB image, got shape {image.shape} dtype {image.dtype}"
        )
