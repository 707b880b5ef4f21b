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


def header_size(data: bytes) -> tuple[str, int, int]:
    """("jpeg" | "png", width, height) from the file's header; ImageDecodeError for another
    format, a missing or corrupt header."""
    if data[:8] == PNG_MAGIC:
        if len(data) < 24 or data[12:16] != b"IHDR":
            raise ImageDecodeError("PNG file is truncated or has no IHDR header")
        w, h = struct.unpack(">II", data[16:24])
        return "png", int(w), int(h)
    if data[:3] == JPEG_MAGIC:
        try:
            for marker, pos, _ in jpeg_segments(data):
                if marker in SOF_MARKERS and pos + 9 <= len(data):
                    h, w = struct.unpack(">HH", data[pos + 5:pos + 9])
                    return "jpeg", int(w), int(h)
                if marker == 0xDA:
                    break
        except JpegStructureError as e:
            raise ImageDecodeError(f"JPEG file is corrupt ({e})") from e
        raise ImageDecodeError("JPEG file has no frame header")
    raise ImageDecodeError("not a JPEG or PNG file")
