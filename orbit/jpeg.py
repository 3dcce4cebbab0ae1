"""The one image encoder for frames: the camera's MJPEG stream, the operator protocol's
requests, the Rerun recording and the stored annotations all encode an RGB view here, so they
agree on the colour order (OpenCV wants BGR) and on the checks."""

from __future__ import annotations

import cv2
import numpy as np

JPEG_QUALITY = 90
"""Default JPEG quality of frames sent over the network or logged."""


def encode_image(image_rgb: np.ndarray, fmt: str = "jpg", quality: int = JPEG_QUALITY) -> bytes:
    """The bytes of an RGB uint8 image as ``fmt`` ("jpg" or "png"; ``quality`` is JPEG's)."""
    image = np.asarray(image_rgb)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be HxWx3 uint8 RGB, got {image.dtype} {image.shape}")
    if fmt not in ("jpg", "png"):
        raise ValueError(f"image format must be 'jpg' or 'png', got {fmt!r}")
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if fmt == "jpg" else []
    ok, buf = cv2.imencode(f".{fmt}", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise ValueError(f"{fmt.upper()} encoding failed")
    return buf.tobytes()


def encode_jpeg(image_rgb: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    """JPEG bytes of an RGB uint8 image."""
    return encode_image(image_rgb, "jpg", quality)


__all__ = ["JPEG_QUALITY", "encode_image", "encode_jpeg"]
