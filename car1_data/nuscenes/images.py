"""Camera images: what prepare stores (the original JPEG or a re-encoded smaller one) and how
an image is decoded at a reduced scale, with the exact pixel transform of each step.

Pixel convention: pixel (u, v) has its centre at integer coordinates, so an image of width
W covers u in [-0.5, W - 0.5). Scaling by s maps a centre u to s*u + (s - 1)/2 (edges to
edges), as OpenCV's resize does; the intrinsics of a scaled image are K' = S K with
S = [[sx, 0, (sx-1)/2], [0, sy, (sy-1)/2], [0, 0, 1]].

libjpeg-turbo's DCT-scaled decode (scale M/8, M = 1..8) is exactly such a scaling by M/8
about the image edges (measured on a linear ramp: scale M/8 to 1e-5, offset within 0.02 px;
tests/test_image_format.py checks it). Its output has ceil(W*M/8) x ceil(H*M/8) pixels: at
5/8, 1600x900 decodes to 1000x563, the 563rd row being a half row (its centre sits on the
original's bottom edge, v = 899.5), filled from the encoder's edge replication, i.e. about
the original's bottom row. car1 keeps that row: the scale stays exactly 5/8 in both axes.
"""
from __future__ import annotations

import math

import cv2
import numpy as np
import simplejpeg

from car1_data.errors import Car1InputError

IMAGE_FORMATS = ("original", "jpeg")
_EPS = 1e-9


def stored_image_size(width: int, height: int, scale: float) -> tuple[int, int]:
    """(width, height) of an image stored at ``scale`` by prepare's jpeg format: the DCT-scaled
    size (ceil) when ``scale`` is a multiple of 1/8, else rounded to whole pixels."""
    eighths = dct_eighths(scale)
    if eighths is not None:
        return dct_scaled_size((width, height), eighths)
    return max(1, int(round(width * scale))), max(1, int(round(height * scale)))


def stored_image_scale(native_size: tuple[int, int], image_format: str, scale: float) -> tuple[float, float]:
    """(sx, sy) of prepare's original pixel -> stored pixel scaling: 1 for the original bytes,
    M/8 for a DCT-scaled decode (the half row kept), stored size / native size otherwise."""
    if image_format == "original":
        return 1.0, 1.0
    eighths = dct_eighths(scale)
    if eighths is not None:
        return eighths / 8, eighths / 8
    w, h = stored_image_size(native_size[0], native_size[1], scale)
    return w / native_size[0], h / native_size[1]


def scale_matrix(sx: float, sy: float) -> np.ndarray:
    """3x3 pixel transform of a scaling by (sx, sy) about the image edges (centres at integers)."""
    return np.array([[sx, 0.0, 0.5 * (sx - 1.0)], [0.0, sy, 0.5 * (sy - 1.0)], [0.0, 0.0, 1.0]], dtype=np.float64)


def resize_matrix(src_size: tuple[int, int], dst_size: tuple[int, int]) -> np.ndarray:
    """3x3 pixel transform of a resize from (w, h) to (w', h'), centre-aligned as OpenCV."""
    return scale_matrix(dst_size[0] / src_size[0], dst_size[1] / src_size[1])


def dct_eighths(scale: float) -> int | None:
    """M when ``scale`` is M/8 for M in 1..8 (a DCT-scaled decode gives it exactly), else None."""
    m = round(scale * 8)
    return int(m) if 1 <= m <= 8 and abs(scale * 8 - m) < 1e-6 else None


# libjpeg-turbo has SIMD inverse DCTs only for these M/8; its 5/8, 6/8 and 7/8 decodes are plain
# C and were measured here at 1.6x (5/8 of a 1600x900 file) to 2x (7/8 of a 1000x563 one) the
# time of the full-size decode, 1/2 at about the full decode's time or less
SIMD_EIGHTHS = (1, 2, 4, 8)


def covering_eighths(scale: float, allowed: tuple[int, ...] = tuple(range(1, 9))) -> int:
    """The smallest M of ``allowed`` (in 1..8, 8 among them) with M/8 >= ``scale``: the
    smallest DCT-scaled decode that still has the resolution asked for (8: full size)."""
    needed = math.ceil(scale * 8 - _EPS)
    return min([m for m in allowed if m >= needed] or [8])


def dct_scaled_size(size: tuple[int, int], eighths: int) -> tuple[int, int]:
    """(w, h) libjpeg-turbo returns when decoding a (w, h) JPEG at eighths/8: rounded up."""
    return -(-size[0] * eighths // 8), -(-size[1] * eighths // 8)


def read_jpeg_file(path: str) -> np.ndarray:
    try:
        return np.fromfile(path, dtype=np.uint8)
    except FileNotFoundError:
        raise Car1InputError(f"camera image {path} not found") from None


def jpeg_size(blob: np.ndarray, source: str) -> tuple[int, int]:
    """(width, height) from a JPEG's header (no decode); ``source`` names it in errors."""
    try:
        height, width, _colour, _subsampling = simplejpeg.decode_jpeg_header(blob)
    except ValueError as err:
        raise Car1InputError(f"camera image {source}: not a readable JPEG ({err})") from None
    return int(width), int(height)


def decode_scaled(blob: np.ndarray, size: tuple[int, int], eighths: int, out: np.ndarray | None = None,
                  colorspace: str = "RGB") -> np.ndarray:
    """A JPEG of ``size`` (w, h) decoded at eighths/8 (DCT-scaled) into ``out`` or a new array:
    (ceil(h*M/8), ceil(w*M/8), 3) uint8. Raises ValueError when the JPEG is not that size or
    cannot be decoded."""
    w, h = dct_scaled_size(size, eighths)
    image = simplejpeg.decode_jpeg(blob, colorspace, min_width=w, min_height=h, buffer=out)
    if image.shape != (h, w, 3):
        raise ValueError(f"decoded size {image.shape[1]}x{image.shape[0]} at {eighths}/8, expected {w}x{h} "
                         f"(a {size[0]}x{size[1]} image)")
    return image


def _integral_eighths(scale: float, native_size: tuple[int, int]) -> int:
    """The smallest DCT scale M/8 >= ``scale`` whose decode has whole pixels in both axes (no
    half row), so that a resize after it composes to an exact centre-aligned scaling."""
    for m in range(covering_eighths(scale), 8):
        if native_size[0] * m % 8 == 0 and native_size[1] * m % 8 == 0:
            return m
    return 8


def stored_jpeg(path: str, native_size: tuple[int, int], image_format: str, scale: float,
                quality: int) -> tuple[np.ndarray, tuple[int, int], np.ndarray]:
    """(JPEG bytes, (w, h), original pixel -> stored pixel 3x3) of one camera image as prepare
    stores it. ``original``: the file's bytes unchanged (nothing decoded). ``jpeg``: decoded
    at ``scale`` (DCT-scaled when it is a multiple of 1/8, else DCT-scaled as far as whole
    pixels allow and resized the rest of the way) and re-encoded at ``quality`` (4:2:0)."""
    blob = read_jpeg_file(path)
    size = jpeg_size(blob, path)
    if size != tuple(native_size):
        raise Car1InputError(f"camera image {path}: JPEG is {size[0]}x{size[1]}, sample_data says "
                             f"{native_size[0]}x{native_size[1]}")
    if image_format == "original":
        return blob, size, np.eye(3)
    eighths = dct_eighths(scale)
    try:
        if eighths is not None:
            image = decode_scaled(blob, size, eighths)
        else:  # exact too: the decode had whole pixels, so the resize composes with it
            decoded = decode_scaled(blob, size, _integral_eighths(scale, size))
            image = cv2.resize(decoded, stored_image_size(size[0], size[1], scale), interpolation=cv2.INTER_AREA)
    except ValueError as err:
        raise Car1InputError(f"camera image {path}: cannot be decoded ({err})") from None
    encoded = simplejpeg.encode_jpeg(image, quality=int(quality), colorspace="RGB", colorsubsampling="420")
    return (np.frombuffer(encoded, dtype=np.uint8), (image.shape[1], image.shape[0]),
            scale_matrix(*stored_image_scale(size, image_format, scale)))


def decode_jpeg(blob: np.ndarray) -> np.ndarray:
    """Stored JPEG bytes -> RGB uint8 (H, W, 3), full size."""
    image = cv2.imdecode(np.asarray(blob, dtype=np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError("stored JPEG cannot be decoded")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
