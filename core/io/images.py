"""Image headers: the format (JPEG or PNG, by magic bytes) and the pixel size a file declares,
read without decoding a pixel (so a decompression bomb or a size that contradicts cameras.json
is refused before any memory is spent on it). The service's upload checks (app/imaging.py)
add completeness checks on top.
"""

from __future__ import annotations

import struct

from core.errors import ImageDecodeError
from core.io.exif import JpegStructureError, jpeg_segments

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
JPEG_MAGIC = b"\xff\xd8\xff"
# JPEG start-of-frame markers (baseline, progressive, lossless, ...); not DHT/JPG/DAC
SOF_MARKERS = frozenset({0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE,
                         0xCF})
# training images (a map build): at most this many pixels and this long a side
MAX_IMAGE_PIXELS = 50_000_000
MAX_IMAGE_SIDE = 20_000


def png_size(data: bytes, complete: bool = False) -> tuple[int, int]:
    """(width, height) of a PNG from its IHDR chunk; with ``complete`` the chunks are walked to
    IEND too (a truncated file never gets there). ImageDecodeError otherwise."""
    if len(data) < 33 or data[12:16] != b"IHDR":
        raise ImageDecodeError("PNG file is truncated or has no IHDR header")
    w, h = struct.unpack(">II", data[16:24])
    if not complete:
        return int(w), int(h)
    pos = 8
    while pos + 8 <= len(data):
        length, ctype = struct.unpack(">I4s", data[pos:pos + 8])
        end = pos + 12 + length
        if end > len(data):
            break
        if ctype == b"IEND":
            return int(w), int(h)
        pos = end
    raise ImageDecodeError("PNG file is truncated (no IEND chunk)")


def jpeg_size(data: bytes, complete: bool = False) -> tuple[int, int]:
    """(width, height) of a JPEG from its frame header (the first one; with ``complete`` the
    last before the scan, and the scan must be followed by an end-of-image marker).
    ImageDecodeError otherwise."""
    size = None
    try:
        for marker, pos, length in jpeg_segments(data):
            if marker in SOF_MARKERS and pos + 9 <= len(data):
                h, w = struct.unpack(">HH", data[pos + 5:pos + 9])
                size = (int(w), int(h))
                if not complete:
                    return size
            if marker == 0xDA:  # start of scan: entropy-coded data follows, ended by EOI
                if size is None:
                    raise ImageDecodeError("JPEG file has no frame header before its scan")
                # inside scans 0xFF is stuffed (FF00) or a restart marker: FFD9 can only be EOI
                if data.find(b"\xff\xd9", pos + 2 + length) < 0:
                    raise ImageDecodeError("JPEG file is truncated (no end-of-image marker)")
                return size
    except JpegStructureError as e:
        raise ImageDecodeError(f"JPEG file is corrupt ({e})") from e
    raise ImageDecodeError("JPEG file is truncated (no image data)" if complete
                           else "JPEG file has no frame header")


def header_size(data: bytes) -> tuple[str, int, int]:
    """("jpeg" | "png", width, height) from the file's header (``png_size`` / ``jpeg_size``,
    not checked for completeness); ImageDecodeError for another format."""
    if data[:8] == PNG_MAGIC:
        return ("png", *png_size(data))
    if data[:3] == JPEG_MAGIC:
        return ("jpeg", *jpeg_size(data))
    raise ImageDecodeError("not a JPEG or PNG file")
