"""Lossless images of a session: PNG (default) or TIFF, 8 or 16 bit, grey or colour.

Arrays are indexed ``[row, col]``; colour arrays are in OpenCV's channel order
(BGR, or BGRA with alpha) and come back exactly as they were written.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from rigcore.errors import SessionError
from sessions._files import atomic_write_bytes
from sessions.schema import IMAGE_FORMATS


def check_image(image: NDArray) -> NDArray:
    """``image`` if it can be stored losslessly (uint8/uint16, (H, W) or (H, W, 1|3|4)), else ValueError."""
    a = np.asarray(image)
    if a.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"images must be uint8 or uint16 to be stored losslessly, got {a.dtype}")
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (3, 4)):
        raise ValueError(f"images must be (H, W) grey or (H, W, 3|4) colour, got shape {a.shape}")
    if a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError(f"image is empty: shape {a.shape}")
    return a


def encode_image(image: NDArray, image_format: str = "png", png_compression: int = 3) -> bytes:
    """The file bytes of ``image`` in ``image_format`` (lossless)."""
    a = check_image(image)
    ext = IMAGE_FORMATS[image_format]
    params: list[int] = []
    if image_format == "png":
        # RLE + PNG row filters: on camera images (sensor noise defeats LZ77 matching) about
        # 2x faster than zlib's default strategy for a smaller file (bench/session_io.py).
        # One fixed row filter (SUB) instead of libpng's adaptive choice, which tries all
        # five filters on every row: on a 1080p frame of the simulated rig the encode takes
        # about half the time (158 -> 85 ms) for a 5 % larger file (2.97 -> 3.13 MB); the
        # pixels are the same (lossless either way). Stored images (level 0) get no filter.
        params = [cv2.IMWRITE_PNG_COMPRESSION, int(png_compression),
                  cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]
        png_filter = getattr(cv2, "IMWRITE_PNG_FILTER", None)  # OpenCV >= 4.11
        if png_filter is not None:
            params += [png_filter, cv2.IMWRITE_PNG_FILTER_SUB if png_compression > 0
                       else cv2.IMWRITE_PNG_FILTER_NONE]
    ok, buf = cv2.imencode(ext, np.ascontiguousarray(a), params)
    if not ok:  # pragma: no cover - OpenCV encodes every checked array
        raise SessionError(f"OpenCV could not encode a {a.dtype} {a.shape} image as {image_format}")
    return buf.tobytes()


def write_image_file(path: Path, image: NDArray, image_format: str = "png", png_compression: int = 3,
                     durable: bool = False) -> None:
    """Encode and write atomically (temporary name, then rename)."""
    atomic_write_bytes(path, encode_image(image, image_format, png_compression), durable)


def read_image_file(path: Path) -> NDArray:
    """The image stored at ``path``, unchanged (bit depth and channels kept); SessionError if unreadable."""
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as e:
        raise SessionError(f"cannot read image {path}: {e}") from None
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise SessionError(
            f"image {path} is not a readable PNG/TIFF file (corrupt or truncated): "
            "re-record the frame or remove its row"
        )
    return img
