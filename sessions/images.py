"""Lossless images of a session: PNG (default) or TIFF, 8 or 16 bit, grey or colour.

Arrays are indexed ``[row, col]``; colour arrays are in OpenCV's channel order
(BGR, or BGRA with alpha) and come back exactly as they were written.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from rigcore.errors import SessionError
from sessions._files import atomic_write_bytes
from sessions.schema import IMAGE_FORMATS

try:  # ISA-L's deflate: the fast PNG encoder (encode_image); OpenCV's zlib without it
    from isal import isal_zlib as _isal_zlib
except ImportError:  # pragma: no cover - a platform without an isal wheel
    _isal_zlib = None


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


#: PNG colour type by channel count (grey, RGB, RGBA: PNG stores RGB order)
_PNG_COLOUR_TYPE = {1: 0, 3: 2, 4: 6}
#: OpenCV's conversion of a BGR(A) array to PNG's RGB(A) order
_TO_RGB = {3: cv2.COLOR_BGR2RGB, 4: cv2.COLOR_BGRA2RGBA}
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_chunk(tag: bytes, data: bytes | memoryview) -> bytes:
    """One PNG chunk: length, type, data, CRC-32 of type and data (PNG spec, Sec. 5.3)."""
    return b"".join((struct.pack(">I", len(data)), tag, data,
                     struct.pack(">I", zlib.crc32(data, zlib.crc32(tag)))))


#: the compressed stream is split into IDAT chunks of at most this many bytes: libpng
#: refuses an IDAT longer than about the uncompressed rows (or 8 MB), and a frame of noise
#: deflates to slightly more than its rows
_IDAT_BYTES = 1 << 20


def png_sub_filtered(a: NDArray) -> NDArray[np.uint8]:
    """The PNG scanlines of a checked image: each row's filter byte 1 (SUB) and its bytes,
    each minus the byte one pixel to its left (modulo 256; PNG spec, Sec. 9.2-9.3).

    ``a`` is uint8 or uint16, (H, W) or (H, W, 3|4) in OpenCV's channel order; the rows are
    in PNG's order (RGB(A), 16-bit samples big-endian). Returns (H, 1 + W * bytes per pixel).
    """
    channels = 1 if a.ndim == 2 else a.shape[2]
    if channels in _TO_RGB:
        a = cv2.cvtColor(a, _TO_RGB[channels])
    if a.dtype == np.uint16:
        a = a.astype(">u2")
    H = a.shape[0]
    rows = np.ascontiguousarray(a).view(np.uint8).reshape(H, -1)
    bpp = channels * a.dtype.itemsize
    out = np.empty((H, rows.shape[1] + 1), np.uint8)
    out[:, 0] = 1
    out[:, 1:bpp + 1] = rows[:, :bpp]
    np.subtract(rows[:, bpp:], rows[:, :-bpp], out=out[:, bpp + 1:])
    return out


def _encode_png_fast(a: NDArray) -> bytes:
    """A PNG of a checked image: SUB-filtered rows deflated by ISA-L at its level 1
    (:mod:`isal.isal_zlib`; its levels 2-3 gave no smaller camera images), in IDAT chunks of
    at most 1 MiB. About 2.5 times faster than libpng + zlib on camera images
    (``bench/session_io.py``); any PNG decoder reads it (a standard zlib stream)."""
    channels = 1 if a.ndim == 2 else a.shape[2]
    H, W = a.shape[:2]
    ihdr = struct.pack(">IIBBBBB", W, H, 8 * a.dtype.itemsize, _PNG_COLOUR_TYPE[channels], 0, 0, 0)
    z = memoryview(_isal_zlib.compress(png_sub_filtered(a), 1))
    idat = [_png_chunk(b"IDAT", z[k:k + _IDAT_BYTES]) for k in range(0, len(z), _IDAT_BYTES)]
    return b"".join([_PNG_SIGNATURE, _png_chunk(b"IHDR", ihdr), *idat, _png_chunk(b"IEND", b"")])


def encode_image(image: NDArray, image_format: str = "png", png_compression: int = 3) -> bytes:
    """The file bytes of ``image`` in ``image_format`` (lossless).

    PNG levels (``png_compression``), three settings in effect: 0 stores the rows (no
    compression; no filter with OpenCV >= 4.11); 1-3 (the default 3, the level itself not
    used) is the fast encoder, one fixed row filter (SUB) and ISA-L's deflate
    (:func:`_encode_png_fast`); 4-9 is libpng with the same filter and zlib's RLE strategy
    (the level not used either: RLE ignores it), about 8 % smaller files on the simulated
    rig's frames for about 2.5 times the time (``bench/session_io.py``). Without the
    ``isal`` package, 1-3 are encoded as 4-9 are.
    """
    a = check_image(image)
    ext = IMAGE_FORMATS[image_format]
    level = int(png_compression)
    params: list[int] = []
    if image_format == "png":
        if 1 <= level <= 3 and _isal_zlib is not None:
            # the acquisition encodes every frame on the CPU that the live pose estimation
            # also needs
            return _encode_png_fast(a)
        # RLE + PNG row filters: on camera images (sensor noise defeats LZ77 matching) about
        # 2x faster than zlib's default strategy for a smaller file (bench/session_io.py).
        # One fixed row filter (SUB) instead of libpng's adaptive choice, which tries all
        # five filters on every row: on a 1080p frame of the simulated rig the encode took
        # about half the time (158 -> 85 ms, an earlier machine) for a 5 % larger file
        # (2.97 -> 3.13 MB); the pixels are the same (lossless either way). Stored images
        # (level 0) get no filter.
        params = [cv2.IMWRITE_PNG_COMPRESSION, level,
                  cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]
        png_filter = getattr(cv2, "IMWRITE_PNG_FILTER", None)  # OpenCV >= 4.11
        if png_filter is not None:
            params += [png_filter, cv2.IMWRITE_PNG_FILTER_SUB if level > 0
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
