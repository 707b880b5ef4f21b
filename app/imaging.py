"""Query image checks before decoding: format by magic bytes (JPEG or PNG only), dimensions
from the header (so a decompression bomb is refused before any pixel is decoded), and
completeness (a truncated file is refused instead of decoding to a partly grey image).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from app.errors import PayloadTooLargeError, UnsupportedMediaTypeError
from core.errors import ImageDecodeError
from core.io.exif import JpegStructureError, jpeg_segments
from core.io.images import PNG_MAGIC, SOF_MARKERS

_OTHER_FORMATS = {b"GIF8": "gif", b"BM": "bmp", b"II*\x00": "tiff", b"MM\x00*": "tiff",
                  b"RIFF": "webp/riff", b"\x00\x00\x00\x0cjP": "jpeg2000", b"%PDF": "pdf"}


@dataclass(frozen=True)
class ImageInfo:
    format: str  # "jpeg" | "png"
    width: int
    height: int


def sniff(data: bytes) -> str:
    """'jpeg' or 'png' by magic bytes; anything else raises (415, or 400 when empty)."""
    if not data:
        raise ImageDecodeError("image is empty")
    if data[:3] == b"\xff\xd8\xff":
        return "jpeg"
    if data[:8] == PNG_MAGIC:
        return "png"
    found = next((name for magic, name in _OTHER_FORMATS.items() if data.startswith(magic)),
                 "unknown")
    raise UnsupportedMediaTypeError(
        f"only JPEG and PNG images are accepted (this file looks like: {found})",
        detected=found)


def _png_info(data: bytes) -> tuple[int, int]:
    if len(data) < 33 or data[12:16] != b"IHDR":
        raise ImageDecodeError("PNG file is truncated or has no IHDR header")
    w, h = struct.unpack(">II", data[16:24])
    pos = 8  # walk the chunks to IEND: a truncated file never gets there
    while pos + 8 <= len(data):
        length, ctype = struct.unpack(">I4s", data[pos:pos + 8])
        end = pos + 12 + length
        if end > len(data):
            break
        if ctype == b"IEND":
            return w, h
        pos = end
    raise ImageDecodeError("PNG file is truncated (no IEND chunk)")


def _jpeg_info(data: bytes) -> tuple[int, int]:
    size = None
    try:
        for marker, pos, length in jpeg_segments(data):
            if marker in SOF_MARKERS and pos + 9 <= len(data):
                h, w = struct.unpack(">HH", data[pos + 5:pos + 9])
                size = (w, h)
            if marker == 0xDA:  # start of scan: entropy-coded data follows, ended by EOI
                if size is None:
                    raise ImageDecodeError("JPEG file has no frame header before its scan")
                # inside scans 0xFF is stuffed (FF00) or a restart marker: FFD9 can only be EOI
                if data.find(b"\xff\xd9", pos + 2 + length) < 0:
                    raise ImageDecodeError("JPEG file is truncated (no end-of-image marker)")
                return size
    except JpegStructureError as e:
        raise ImageDecodeError(f"JPEG file is corrupt ({e})") from e
    raise ImageDecodeError("JPEG file is truncated (no image data)")


def inspect(data: bytes, max_pixels: int) -> ImageInfo:
    """Format and header size of an upload; raises for non-JPEG/PNG, truncated, oversized."""
    fmt = sniff(data)
    w, h = _png_info(data) if fmt == "png" else _jpeg_info(data)
    if w <= 0 or h <= 0:
        raise ImageDecodeError(f"{fmt.upper()} header gives an empty image ({w}x{h})")
    if w * h > max_pixels:
        raise PayloadTooLargeError(
            f"image is {w}x{h} = {w * h} pixels, more than the limit of {max_pixels}",
            width=w, height=h, max_pixels=max_pixels)
    return ImageInfo(fmt, w, h)
