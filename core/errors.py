"""Typed errors. Every error scanloc raises on purpose derives from ScanlocError.

The HTTP layer maps these to 4xx JSON bodies; the CLI prints them and exits non-zero.
"""

from __future__ import annotations


class ScanlocError(Exception):
    """Base class. ``code`` is a stable machine-readable identifier."""

    code = "scanloc_error"
    status = 400

    def __init__(self, message: str, **details: object) -> None:
        super().__init__(message)
        self.message = message
        self.details = details


class InvalidInputError(ScanlocError, ValueError):
    """An argument has the wrong shape, type or value."""

    code = "invalid_input"


class ImageDecodeError(InvalidInputError):
    """Bytes that are not a decodable JPEG/PNG image."""

    code = "invalid_image"


class SceneFormatError(ScanlocError):
    """A scene directory does not follow SCENE_FORMAT.md."""

    code = "invalid_scene"


class MapFormatError(ScanlocError):
    """A stored map is missing, corrupt, or of an unsupported version."""

    code = "invalid_map"


class MapNotFoundError(ScanlocError):
    code = "map_not_found"
    status = 404
