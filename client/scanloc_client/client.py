"""The synchronous client of the scanloc HTTP API (openapi/openapi.json).

Retries: a 503 (overloaded or not ready: the server did nothing with the request) is retried
by every call, after the response's Retry-After seconds (capped at ``max_retry_after``) or
else an exponential backoff. A connection that could not be made (connect error or timeout,
no free pooled connection: nothing was sent) is retried by every call too. A connection that
broke after the request went out is retried only by the calls that are safe to repeat: the
GETs, DELETE /maps/{id} and POST /localize (it changes no state), never POST /maps (the build
may have been accepted: a second one would be refused with 409 or replace the map). The
client's own read/write timeouts are not retried (the server may still be working: raise
``timeout`` instead). After the retries the last error is raised.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import IO, Any, Literal
from urllib.parse import quote

import httpx

from ._version import __version__
from .errors import (
    ConnectionFailed,
    InvalidResponse,
    JobFailed,
    ScanlocError,
    Timeout,
    WaitTimeout,
    error_from_response,
    parse_retry_after,
)
from .images import ImageInput, encode_image
from .intrinsics import Intrinsics
from .models import Job, JobState, Localization, MapInfo, MapList

__all__ = ["Client"]

Archive = str | os.PathLike[str] | bytes | IO[bytes]
BuildBody = Callable[[contextlib.ExitStack], dict[str, Any]]
IntrinsicsMode = Literal["exact", "approximate", "unknown"]
INTRINSICS_MODES: tuple[IntrinsicsMode, ...] = ("exact", "approximate", "unknown")

# nothing was sent: safe to repeat for every call
_NOT_SENT = (httpx.ConnectError, httpx.ConnectTimeout, httpx.PoolTimeout)
# the connection broke after (part of) the request went out: only idempotent calls repeat
_BROKEN = (httpx.NetworkError, httpx.RemoteProtocolError)


def _path(*parts: str) -> str:
    return "/" + "/".join(quote(p, safe="") for p in parts)


def _intrinsics_fields(intrinsics: Intrinsics | IntrinsicsMode | None,
                       separate: Sequence[object], width: int | None,
                       height: int | None) -> dict[str, str]:
    """The form fields of localize()'s ``intrinsics`` argument; ValueError when it
    contradicts the other arguments."""
    if intrinsics is None:
        return {}
    if not isinstance(intrinsics, Intrinsics):
        if intrinsics not in INTRINSICS_MODES:
            raise ValueError(f"intrinsics must be an Intrinsics or one of {INTRINSICS_MODES}, "
                             f"got {intrinsics!r}")
        return {"intrinsics": intrinsics}
    if any(v is not None for v in separate):
        raise ValueError("give the intrinsics either as intrinsics=Intrinsics(...) or as fx, "
                         "fy, cx, cy, dist, not both")
    for name, given, own in (("width", width, intrinsics.width),
                             ("height", height, intrinsics.height)):
        if given is not None and int(given) != own:
            raise ValueError(f"{name} {given} differs from the intrinsics' {name} {own}")
    return intrinsics.form()


class Client:
    """A scanloc server at ``url`` (e.g. ``"http://localhost:8000"``; a path prefix is kept).

    api_key: the admin key, sent as ``X-API-Key`` (admin calls need it; GET /maps shows more
    with it). timeout: seconds per request (connect, each read and write; a float or an
    httpx.Timeout); a localization may wait in the server's queue, keep it above the server's
    SCANLOC_REQUEST_TIMEOUT_S (30 s). retries: extra attempts after a 503 or a connection
    failure (0 disables them). backoff: seconds before the first retry without Retry-After,
    doubling after each. max_retry_after: cap on any one wait, seconds. transport: an httpx
    transport (tests, proxies, a Unix socket); sleep and clock: the waits' functions (tests).
    A context manager: ``with Client(url) as c: ...`` closes the connections.
    """

    def __init__(self, url: str, api_key: str | None = None,
                 timeout: float | httpx.Timeout = 30.0, retries: int = 3, backoff: float = 0.5,
                 transport: httpx.BaseTransport | None = None, *,
                 max_retry_after: float = 30.0, headers: Mapping[str, str] | None = None,
                 sleep: Callable[[float], None] = time.sleep,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if retries < 0:
            raise ValueError(f"retries must be >= 0, got {retries}")
        if backoff < 0 or max_retry_after < 0:
            raise ValueError("backoff and max_retry_after must be >= 0")
        self.url = url
        self.retries = retries
        self.backoff = backoff
        self.max_retry_after = max_retry_after
        self._sleep = sleep
        self._clock = clock
        base_headers = {"User-Agent": f"scanloc-client/{__version__}"} | dict(headers or {})
        if api_key:
            base_headers["X-API-Key"] = api_key
        self._http = httpx.Client(base_url=url, timeout=timeout, headers=base_headers,
                                  transport=transport)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Client({self.url!r})"

    # ---- transport -------------------------------------------------------------------------

    def _delay(self, attempt: int, retry_after: float | None = None) -> float:
        """Seconds before retry ``attempt`` (0-based): Retry-After, else the backoff."""
        wait = self.backoff * 2.0 ** attempt if retry_after is None else retry_after
        return min(max(wait, 0.0), self.max_retry_after)

    def _request(self, method: str, path: str, body: BuildBody | None = None,
                 idempotent: bool = True, params: Mapping[str, str] | None = None
                 ) -> httpx.Response:
        """The 2xx response of ``method path``, after the retries; a typed error otherwise.
        ``body`` builds the request's keyword arguments afresh for each attempt (files it
        opens go on the ExitStack and are closed after the attempt)."""
        attempt = 0
        while True:
            error: ScanlocError
            retry_after: float | None = None
            try:
                with contextlib.ExitStack() as stack:
                    kwargs = body(stack) if body is not None else {}
                    response = self._http.request(method, path, params=params, **kwargs)
            except _NOT_SENT as e:
                error = ConnectionFailed(None, "connection_error", f"{method} {path}: {e!r}")
                error.__cause__ = e
            except httpx.TimeoutException as e:
                raise Timeout(None, "client_timeout",
                              f"{method} {path}: no answer within the client's timeout "
                              f"({type(e).__name__})") from e
            except _BROKEN as e:
                if not idempotent:
                    raise ConnectionFailed(None, "connection_error", f"{method} {path}: {e!r} "
                                           "(the request may have been received: not retried)"
                                           ) from e
                error = ConnectionFailed(None, "connection_error", f"{method} {path}: {e!r}")
                error.__cause__ = e
            else:
                if response.is_success:
                    return response
                error = error_from_response(response)
                if response.status_code != 503:
                    raise error
                retry_after = parse_retry_after(response.headers.get("retry-after"))
            if attempt >= self.retries:
                raise error
            self._sleep(self._delay(attempt, retry_after))
            attempt += 1

    def _json(self, response: httpx.Response) -> Any:
        try:
            return response.json()
        except (ValueError, UnicodeDecodeError) as e:
            raise InvalidResponse(response.status_code, "invalid_response",
                                  f"{response.request.method} {response.request.url.path}: the "
                                  f"body is not JSON ({response.headers.get('content-type')})",
                                  request_id=response.headers.get("x-request-id")) from e

    def _object(self, response: httpx.Response) -> dict[str, Any]:
        doc = self._json(response)
        if not isinstance(doc, dict):
            raise InvalidResponse(response.status_code, "invalid_response",
                                  "the body is not a JSON object")
        return doc

    # ---- localization ----------------------------------------------------------------------

    def localize(self, image: ImageInput, *, fx: float | None = None, fy: float | None = None,
                 cx: float | None = None, cy: float | None = None,
                 map_id: str | Sequence[str] | None = None,
                 prior: Mapping[str, Any] | str | None = None,
                 width: int | None = None, height: int | None = None,
                 min_confidence: float | None = None,
                 dist: tuple[float, ...] | None = None, render: bool = False,
                 intrinsics: Intrinsics | IntrinsicsMode | None = None,
                 render_format: Literal["png", "jpeg"] = "png") -> Localization:
        """Localize one photo (POST /localize); safe to retry.

        image: a JPEG/PNG file path, JPEG/PNG bytes, or a uint8 array (H x W grey or
        H x W x 3 BGR, sent as PNG; needs OpenCV). fx, fy: focal lengths, pixels; cx, cy:
        principal point, pixels (pixel centres at integer coordinates, OpenCV), all of the
        image as displayed; fx, fy may be omitted for a JPEG whose EXIF has a focal length,
        cx, cy then default to the image centre (the response's ``intrinsics`` says which
        were used). dist: OpenCV distortion (k1, k2, p1, p2[, k3]). map_id: the map (None:
        the server's default map), or several: the answer is the best-supported one, its
        ``map_id`` the map it came from, ``attempts`` every map's answer. prior: a pose
        prior, sent as JSON:
        ``{"position": [x, y, z], "radius_m": r}`` (metres, map frame)
        and/or ``{"rotation_wxyz": [...], "rotation_tolerance_deg": d}`` (cam_from_world)
        and/or ``{"gravity_cam": [...], "gravity_world": [...], "gravity_tolerance_deg": d}``.
        width, height: checked against the decoded image (422 if they differ).
        min_confidence: the confidence a pose needs to be a success (default: the map's).
        render: also return the picture of the localization (``render_png``, PNG bytes, or
        with render_format="jpeg" ``render_jpeg``, JPEG bytes about a tenth the size).
        intrinsics: an :class:`Intrinsics` (instead of fx, fy, cx, cy, dist: its fields, its
        width and height and its mode are sent), or how far to trust fx, fy: "exact",
        "approximate" (the focal length is estimated with the pose) or "unknown" (fx, fy
        not needed); default: the server's (exact with fx, fy, approximate from the EXIF).

        Returns the Localization; ``success`` false (no pose, or one the confidence gate
        refused) is returned, not raised. Raises InvalidRequest, NotFound (unknown map),
        PayloadTooLarge, Overloaded (503 after the retries), Timeout, ServerError, ...
        """
        name, data, ctype = encode_image(image)
        form: dict[str, str | list[str]] = {k: repr(float(v)) for k, v in
                                (("fx", fx), ("fy", fy), ("cx", cx), ("cy", cy))
                                if v is not None}
        if dist is not None:
            form["dist"] = ",".join(repr(float(v)) for v in dist)
        form.update(_intrinsics_fields(intrinsics, (fx, fy, cx, cy, dist), width, height))
        if map_id is not None:
            form["map_id"] = map_id if isinstance(map_id, str) else list(map_id)
        if width is not None:
            form["width"] = str(int(width))
        if height is not None:
            form["height"] = str(int(height))
        if min_confidence is not None:
            form["min_confidence"] = repr(float(min_confidence))
        if prior is not None:
            form["prior"] = prior if isinstance(prior, str) else json.dumps(dict(prior),
                                                                            allow_nan=False)

        def body(_: contextlib.ExitStack) -> dict[str, Any]:
            return {"data": form, "files": {"image": (name, data, ctype)}}

        path = "/localize"
        if render:
            path += "?render=true" + ("&render_format=jpeg" if render_format == "jpeg" else "")
        elif render_format not in ("png", "jpeg"):
            raise ValueError(f"render_format must be 'png' or 'jpeg', got {render_format!r}")
        response = self._request("POST", path, body, idempotent=True)
        return Localization.from_json(self._object(response))

    # ---- maps and jobs ---------------------------------------------------------------------

    def list_maps(self) -> MapList:
        """GET /maps: the served maps (with the admin key also build statistics and the map
        directories that failed to load)."""
        return MapList.from_json(self._object(self._request("GET", "/maps")))

    def get_map(self, map_id: str) -> MapInfo:
        """GET /maps/{map_id}; NotFound (code ``map_not_found``) for an unknown map."""
        return MapInfo.from_json(self._object(self._request("GET", _path("maps", map_id))))

    def build_map(self, map_id: str, scene_path: str | None = None,
                  archive: Archive | None = None, preset: Literal["paper", "fast"] | None = None,
                  config: Mapping[str, Any] | None = None) -> Job:
        """Start building map ``map_id`` (admin, POST /maps): returns the queued Job; poll it
        with :meth:`wait`. An existing map of that id is replaced when the job succeeds.

        Give exactly one scene source: ``scene_path``, a scene directory on the server under
        its SCANLOC_SCENE_ROOT, or ``archive``, a tar/tar.gz/tar.bz2/tar.xz/zip of a scene
        directory (docs/SCENE_FORMAT.md) as a file path (streamed), bytes or a binary file.
        preset: "fast" (the server's default) or "paper"; config: overrides merged over it.

        Not retried once the request may have reached the server (a lost answer does not
        submit a second build); 503s and refused connections are retried. Raises Conflict
        (a job for that map is in progress), Forbidden (scene_path disabled, wrong key),
        InvalidRequest, PayloadTooLarge, Unauthorized, ...
        """
        if (scene_path is None) == (archive is None):
            raise ValueError("give exactly one of scene_path and archive")
        fields: dict[str, Any] = {"map_id": map_id}
        if preset is not None:
            fields["preset"] = preset
        if config is not None:
            fields["config"] = dict(config)
        body: BuildBody
        if archive is None:
            payload = fields | {"scene_path": scene_path}
            body = lambda _: {"json": payload}  # noqa: E731
        else:
            form = {k: json.dumps(v) if k == "config" else v for k, v in fields.items()}
            body = self._archive_body(archive, form)
        return Job.from_json(self._object(self._request("POST", "/maps", body,
                                                        idempotent=False)))

    @staticmethod
    def _archive_body(archive: Archive, form: dict[str, str]) -> BuildBody:
        if isinstance(archive, bytes):
            data = archive
            return lambda _: {"data": form, "files": {
                "archive": ("scene.tar", data, "application/octet-stream")}}
        if isinstance(archive, str | os.PathLike):
            path = Path(archive)
            if not path.is_file():
                raise FileNotFoundError(f"archive {path} is not a file")

            def from_path(stack: contextlib.ExitStack) -> dict[str, Any]:
                f = stack.enter_context(path.open("rb"))
                return {"data": form, "files": {"archive": (path.name, f,
                                                            "application/octet-stream")}}
            return from_path
        fileobj = archive
        start = fileobj.tell() if fileobj.seekable() else None

        def from_file(_: contextlib.ExitStack) -> dict[str, Any]:
            if start is not None:
                fileobj.seek(start)
            return {"data": form, "files": {"archive": ("scene.tar", fileobj,
                                                        "application/octet-stream")}}
        return from_file

    def job(self, job_id: str | Job) -> Job:
        """GET /jobs/{id} (admin): the job's state, progress and error."""
        jid = job_id.id if isinstance(job_id, Job) else job_id
        return Job.from_json(self._object(self._request("GET", _path("jobs", jid))))

    def jobs(self, state: JobState | None = None, map_id: str | None = None,
             limit: int = 100) -> list[Job]:
        """GET /jobs (admin): the build jobs, newest first, optionally of one state and one
        map."""
        params = {"limit": str(limit)}
        if state is not None:
            params["state"] = state
        if map_id is not None:
            params["map_id"] = map_id
        body = self._object(self._request("GET", "/jobs", params=params))
        items = body.get("jobs")
        if not isinstance(items, list):
            raise InvalidResponse(None, "invalid_response", "not a job list (no 'jobs' array)")
        return [Job.from_json(j) for j in items]

    def cancel(self, job_id: str | Job) -> Job:
        """DELETE /jobs/{id} (admin): cancel a queued or running build and remove its record
        (an ended job's record is removed too); returns its last record (state
        ``cancelled``, or how it had ended; the map served before stays). NotFound after."""
        jid = job_id.id if isinstance(job_id, Job) else job_id
        return Job.from_json(self._object(self._request("DELETE", _path("jobs", jid),
                                                        idempotent=False)))

    def wait(self, job_id: str | Job, timeout: float = 1800.0, poll: float = 1.0,
             on_progress: Callable[[Job], None] | None = None) -> Job:
        """Poll the job every ``poll`` seconds until it is done; returns it once succeeded
        (the map is then served). ``on_progress`` is called with each record polled (e.g.
        ``lambda j: print(j.progress.stage, j.progress.fraction, j.progress.eta_s)``).
        Raises JobFailed (``.job``: its record, the error in its message) when it failed or
        was cancelled, WaitTimeout (``.job``: its last record; the job keeps running) when it
        is not done within ``timeout`` seconds."""
        if poll <= 0 or timeout < 0:
            raise ValueError("poll must be > 0 and timeout >= 0 (seconds)")
        deadline = self._clock() + timeout
        while True:
            job = self.job(job_id)
            if on_progress is not None:
                on_progress(job)
            if job.state == "succeeded":
                return job
            if job.state in ("failed", "cancelled"):
                raise JobFailed(job)
            left = deadline - self._clock()
            if left <= 0:
                raise WaitTimeout(job, timeout)
            self._sleep(min(poll, left))

    def delete_map(self, map_id: str, force: bool = False) -> None:
        """DELETE /maps/{map_id} (admin): stop serving the map and delete its files. The
        default map needs ``force=True`` (Conflict, code ``default_map``, otherwise); a map
        with a job in progress is a Conflict. A retry after a lost answer may get NotFound:
        the map is gone either way."""
        params = {"force": "true"} if force else None
        self._request("DELETE", _path("maps", map_id), params=params)
