"""Query image checks before decoding: format by magic bytes (JPEG or PNG only), dimensions
from the header (so a decompression bomb is refused before any pixel is decoded), and
completeness (a truncated file is refused instead of decoding to a partly grey image).
"""

from __future__ import annotations

from dataclasses import dataclass

from app.errors import PayloadTooLargeError, UnsupportedMediaTypeError
from core.errors import ImageDecodeError
from core.io.images import JPEG_MAGIC, PNG_MAGIC, jpeg_size, png_size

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
    if data[:3] == JPEG_MAGIC:
        return "jpeg"
    if data[:8] == PNG_MAGIC:
        return "png"
    found = next((name for magic, name in _OTHER_FORMATS.items() if data.startswith(magic)),
                 "unknown")
    raise UnsupportedMediaTypeError(
        f"only JPEG and PNG images are accepted (this file looks like: {found})",
        detected=found)


def inspect(data: bytes, max_pixels: int) -> ImageInfo:
    """Format and header size of an upload; raises for non-JPEG/PNG, truncated, oversized."""
    fmt = sniff(data)
    w, h = png_size(data, complete=True) if fmt == "png" else jpeg_size(data, complete=True)
    if w <= 0 or h <= 0:
        raise ImageDecodeError(f"{fmt.upper()} header gives an empty image ({w}x{h})")
    if w * h > max_pixels:
        raise PayloadTooLargeError(
            f"image is {w}x{h} = {w * h} pixels, more than the limit of {max_pixels}",
            width=w, height=h, max_pixels=max_pixels)
    return ImageInfo(fmt, w, h)
