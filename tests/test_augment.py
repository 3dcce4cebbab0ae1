"""The augmented box must stay on the augmented subject, or every round teaches the wrong place."""

from __future__ import annotations

import numpy as np
import pytest

from trainee.augment import (
    IDENTITY,
    AugmentConfig,
    apply_affine,
    augment,
    augment_batch,
    colour_jitter,
    random_affine,
    transform_box,
)

NO_COLOUR = {"brightness": 0.0, "contrast": 0.0, "saturation": 0.0, "hue": 0.0}


def _scene(height: int = 96, width: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """A white rectangle on black, so its bounding box can be read back from the pixels."""
    image = np.zeros((height, width, 3), dtype=np.uint8)
    box = np.array([30.0, 20.0, 70.0, 60.0])
    image[20:60, 30:70] = 255
    return image, box


def _bright_bbox(image: np.ndarray) -> np.ndarray | None:
    ys, xs = np.nonzero(image[..., 0] > 127)
    if xs.size == 0:
        return None
    return np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], dtype=np.float64)


def test_box_follows_the_object() -> None:
    # A black border keeps the mean-colour fill dark, so only the rectangle is bright.
    image, box = _scene()
    config = AugmentConfig(**NO_COLOUR, min_box_fraction=0.0)
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(30):
        out, moved = augment(image, box, rng, config)
        seen = _bright_bbox(out)
        if moved is None:
            assert seen is None or (seen[2] - seen[0]) * (seen[3] - seen[1]) < 2.0
            continue
        assert seen is not None
        np.testing.assert_allclose(moved, seen, atol=2.0)
        checked += 1
    assert checked >= 20


def test_box_follows_the_object_with_colour_jitter() -> None:
    image, box = _scene()
    config = AugmentConfig(min_box_fraction=0.0)
    rng = np.random.default_rng(1)
    for _ in range(10):
        out, moved = augment(image, box, rng, config)
        seen = _bright_bbox(out)
        assert moved is not None and seen is not None
        np.testing.assert_allclose(moved, seen, atol=2.0)


def test_flip_mirrors_the_box() -> None:
    image, box = _scene()
    config = AugmentConfig(
        **NO_COLOUR, flip_probability=1.0, scale_range=(1.0, 1.0), translate_fraction=0.0
    )
    out, moved = augment(image, box, np.random.default_rng(0), config)
    width = image.shape[1]
    np.testing.assert_allclose(moved, [width - 70.0, 20.0, width - 30.0, 60.0])
    np.testing.assert_array_equal(out, image[:, ::-1])


def test_shapes_and_dtypes_preserved() -> None:
    image = np.random.default_rng(0).integers(0, 256, (50, 70, 3), dtype=np.uint8)
    out, moved = augment(
        image, np.array([5.0, 5.0, 40.0, 30.0]), np.random.default_rng(3), AugmentConfig()
    )
    assert out.shape == image.shape and out.dtype == np.uint8
    assert moved is None or (moved.shape == (4,) and moved.dtype == np.float64)
    jittered = colour_jitter(image, np.random.default_rng(0), AugmentConfig())
    assert jittered.shape == image.shape and jittered.dtype == np.uint8


def test_none_box_stays_none() -> None:
    image, _ = _scene()
    for seed in range(5):
        _, moved = augment(image, None, np.random.default_rng(seed), AugmentConfig())
        assert moved is None


def test_box_cropped_out_becomes_none() -> None:
    size = (100, 100)
    shift_right = np.array([[1.0, 0.0, 40.0], [0.0, 1.0, 0.0]])
    # 40 px right: only 10 of the box's 40 px width remain, a quarter of its area.
    assert transform_box(np.array([50.0, 10.0, 90.0, 50.0]), shift_right, size, 0.5) is None
    kept = transform_box(np.array([50.0, 10.0, 90.0, 50.0]), shift_right, size, 0.2)
    np.testing.assert_allclose(kept, [90.0, 10.0, 100.0, 50.0])
    # A zoom that crops the image's corner away removes a box that sat in that corner.
    image, _ = _scene()
    corner = np.array([0.0, 0.0, 12.0, 12.0])
    zoom = AugmentConfig(
        **NO_COLOUR, flip_probability=0.0, scale_range=(2.0, 2.0), translate_fraction=0.0
    )
    _, moved = augment(image, corner, np.random.default_rng(0), zoom)
    assert moved is None


def test_identity_leaves_image_and_box_alone() -> None:
    image, box = _scene()
    np.testing.assert_array_equal(apply_affine(image, IDENTITY), image)
    np.testing.assert_allclose(transform_box(box, IDENTITY, image.shape[:2]), box)


def test_same_seed_same_output() -> None:
    image = np.random.default_rng(0).integers(0, 256, (64, 80, 3), dtype=np.uint8)
    box = np.array([10.0, 10.0, 50.0, 40.0])
    a_images, a_boxes = augment_batch(image, box, 5, np.random.default_rng(7), AugmentConfig())
    b_images, b_boxes = augment_batch(image, box, 5, np.random.default_rng(7), AugmentConfig())
    np.testing.assert_array_equal(a_images, b_images)
    for a, b in zip(a_boxes, b_boxes, strict=True):
        assert (a is None and b is None) or np.array_equal(a, b)
    c_images, _ = augment_batch(image, box, 5, np.random.default_rng(8), AugmentConfig())
    assert not np.array_equal(a_images[1:], c_images[1:])


def test_batch_starts_with_the_original() -> None:
    image, box = _scene()
    images, boxes = augment_batch(image, box, 4, np.random.default_rng(0), AugmentConfig())
    assert images.shape == (4, *image.shape) and images.dtype == np.uint8
    assert len(boxes) == 4
    np.testing.assert_array_equal(images[0], image)
    np.testing.assert_array_equal(boxes[0], box)
    images, boxes = augment_batch(
        image, None, 3, np.random.default_rng(0), AugmentConfig(), include_original=False
    )
    assert images.shape[0] == 3 and boxes == [None, None, None]


def test_random_affine_is_flip_scale_translate() -> None:
    config = AugmentConfig(scale_range=(0.5, 2.0), translate_fraction=0.3)
    rng = np.random.default_rng(0)
    for _ in range(20):
        matrix = random_affine(rng, config, (60, 80))
        assert matrix.shape == (2, 3)
        assert matrix[0, 1] == 0.0 and matrix[1, 0] == 0.0
        assert 0.5 <= matrix[1, 1] <= 2.0 and abs(matrix[0, 0]) == matrix[1, 1]


def test_bad_config_rejected() -> None:
    with pytest.raises(ValueError, match="scale_range"):
        AugmentConfig(scale_range=(1.2, 0.8))
    with pytest.raises(ValueError, match="flip_probability"):
        AugmentConfig(flip_probability=2.0)
