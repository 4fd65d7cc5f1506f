"""Camera images: decode (reduced-size where the scale allows), resize, encode, and the
intrinsics of the resized image.

Pixel convention: pixel (u, v) has its centre at integer coordinates, as OpenCV's
resize assumes, so resizing by s maps a centre u to s*u + (s - 1)/2. The intrinsics of a
resized image are K' = S K with S = [[sx, 0, (sx-1)/2], [0, sy, (sy-1)/2], [0, 0, 1]].
"""
from __future__ import annotations

import cv2
import numpy as np

from car1_data.errors import Car1InputError


def stored_image_size(width: int, height: int, scale: float) -> tuple[int, int]:
    """(width, height) of an image stored at ``scale``: rounded to whole pixels."""
    return max(1, int(round(width * scale))), max(1, int(round(height * scale)))


def resize_matrix(src_size: tuple[int, int], dst_size: tuple[int, int]) -> np.ndarray:
    """3x3 pixel transform of a resize from (w, h) to (w', h'), centre-aligned as OpenCV."""
    sx = dst_size[0] / src_size[0]
    sy = dst_size[1] / src_size[1]
    return np.array([[sx, 0.0, 0.5 * (sx - 1.0)], [0.0, sy, 0.5 * (sy - 1.0)], [0.0, 0.0, 1.0]], dtype=np.float64)


def _reduced_flag(scale: float, native_size: tuple[int, int]) -> tuple[int, int]:
    """The largest JPEG DCT reduction (1/2, 1/4, 1/8) not below ``scale`` that divides the
    native size exactly (so the pixel grid stays centre-aligned), as (cv2 flag, factor)."""
    for factor, flag in ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4), (2, cv2.IMREAD_REDUCED_COLOR_2)):
        if scale <= 1.0 / factor and native_size[0] % factor == 0 and native_size[1] % factor == 0:
            return flag, factor
    return cv2.IMREAD_COLOR, 1


def load_resized(path: str, size: tuple[int, int], native_size: tuple[int, int]) -> np.ndarray:
    """Decode a JPEG to BGR uint8 of ``size`` (w, h). Uses the decoder's reduced-size decoding
    when the target is at most half the native size (the image is then decoded straight to
    1/2, 1/4 or 1/8 and resized the rest of the way)."""
    try:
        blob = np.fromfile(path, dtype=np.uint8)
    except FileNotFoundError:
        raise Car1InputError(f"camera image {path} not found") from None
    scale = min(size[0] / native_size[0], size[1] / native_size[1])
    flag, factor = _reduced_flag(scale, native_size)
    image = cv2.imdecode(blob, flag)
    if image is None:
        raise Car1InputError(f"camera image {path}: cannot be decoded (truncated or not a JPEG)")
    expect = (native_size[0] // factor, native_size[1] // factor)
    if (image.shape[1], image.shape[0]) != expect:
        raise Car1InputError(
            f"camera image {path}: decoded size {image.shape[1]}x{image.shape[0]}, expected {native_size[0]}x{native_size[1]} "
            f"as sample_data says"
        )
    if (image.shape[1], image.shape[0]) != tuple(size):
        image = cv2.resize(image, tuple(size), interpolation=cv2.INTER_AREA)
    return image


def encode_jpeg(image: np.ndarray, quality: int) -> np.ndarray:
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.ravel()


def decode_jpeg(blob: np.ndarray) -> np.ndarray:
    """Stored JPEG bytes -> RGB uint8 (H, W, 3)."""
    image = cv2.imdecode(np.asarray(blob, dtype=np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError("stored JPEG cannot be decoded")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
