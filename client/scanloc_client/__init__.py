"""Typed Python client of the scanloc visual-localization HTTP API.

    from scanloc_client import Client

    with Client("http://localhost:8000") as c:
        loc = c.localize("q.jpg", fx=525, fy=525, cx=319.5, cy=239.5)
        if loc.success:
            print(loc.world_from_cam.position, loc.world_from_cam.quaternion_xyzw)

Poses are in metres in the map's frame; ``cam_from_world`` is ``x_cam = R @ x_world + t`` with
OpenCV camera axes. Errors are :class:`ScanlocError` subclasses carrying the API's error code.
:class:`Intrinsics` converts what ARKit, ARCore, Camera2, WebXR or EXIF report into the
intrinsics to send (``c.localize("q.jpg", intrinsics=k)``; docs/cameras.md).
Needs httpx only (numpy and OpenCV for array images: ``scanloc-client[arrays]``).
"""

from ._version import __version__
from .client import Client
from .errors import (
    Conflict,
    ConnectionFailed,
    Forbidden,
    InvalidRequest,
    InvalidResponse,
    JobFailed,
    NotFound,
    Overloaded,
    PayloadTooLarge,
    ScanlocError,
    ServerError,
    Timeout,
    Unauthorized,
    WaitTimeout,
)
from .images import ImageInput
from .intrinsics import Intrinsics
from .models import (
    Bounds,
    CamFromWorld,
    FailedMap,
    Job,
    JobProgress,
    Localization,
    MapAttempt,
    MapInfo,
    MapList,
    Timings,
    UsedIntrinsics,
    WorldFromCam,
)

__all__ = [
    "Bounds",
    "CamFromWorld",
    "Client",
    "Conflict",
    "ConnectionFailed",
    "FailedMap",
    "Forbidden",
    "ImageInput",
    "Intrinsics",
    "InvalidRequest",
    "InvalidResponse",
    "Job",
    "JobFailed",
    "JobProgress",
    "Localization",
    "MapAttempt",
    "MapInfo",
    "MapList",
    "NotFound",
    "Overloaded",
    "PayloadTooLarge",
    "ScanlocError",
    "ServerError",
    "Timeout",
    "Timings",
    "Unauthorized",
    "UsedIntrinsics",
    "WaitTimeout",
    "WorldFromCam",
    "__version__",
]
