"""The loaded maps, keyed by map id (= directory name under models_dir).

A ``Map`` is immutable and fully in memory once loaded, so swapping one in is a single
dictionary assignment under a lock: a query that already holds the old object finishes on
it, the next one gets the new map. Maps that fail validation at startup are skipped (and
listed in ``failed``) so the service still starts with the others.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import re
import shutil
import threading
import uuid
from collections.abc import Callable
from pathlib import Path

from core.errors import MapNotFoundError
from core.io.mapio import Map, check_map_id, load_map

log = logging.getLogger(__name__)

Loader = Callable[[Path], Map]
# an absolute path in an error message: '/' not preceded by a name character, then components
_ABSOLUTE_PATH = re.compile(r"(?<![\w.~-])/(?:[^\s'\"/:,()]+/)*([^\s'\"/:,()]+)")


class MapRegistry:
    def __init__(self, models_dir: Path, loader: Loader = load_map) -> None:
        self.models_dir = Path(models_dir)
        self._loader = loader
        self._maps: dict[str, Map] = {}
        self._failed: dict[str, str] = {}
        self._lock = threading.Lock()

    # --- loading -----------------------------------------------------------------------
    def load_all(self) -> None:
        """Load every map directory under models_dir (hidden directories are skipped)."""
        if not self.models_dir.is_dir():
            log.warning("models dir %s does not exist: no maps loaded", self.models_dir)
            return
        for d in sorted(self.models_dir.iterdir()):
            if d.name.startswith(".") or not d.is_dir():
                continue
            try:
                m = self.load(d.name)
            except Exception as e:  # one bad map must not stop the service
                reason = getattr(e, "message", None) or f"{type(e).__name__}: {e}"
                with self._lock:  # GET /maps shows it: no server paths there, only in the log
                    self._failed[d.name] = self._public_reason(reason, d)
                log.error("skipping map %r in %s: %s", d.name, d, reason)
                continue
            log.info("loaded map %r version %s (%d 3D keypoints)", m.map_id, m.version,
                     m.n_keypoints)

    def _public_reason(self, reason: str, map_dir: Path) -> str:
        """``reason`` with the map directory's path replaced by its name (the map id) and any
        other absolute path by its last component: server paths are for the log only."""
        paths = {str(map_dir)}
        with contextlib.suppress(OSError, RuntimeError):
            paths.add(str(map_dir.resolve()))
        for path in sorted(paths, key=len, reverse=True):  # the longer one first
            reason = reason.replace(path, map_dir.name)
        return _ABSOLUTE_PATH.sub(lambda m: m.group(1), reason)

    def load(self, map_id: str) -> Map:
        """Load models_dir/<map_id> from disk and swap it in; returns the new map."""
        check_map_id(map_id)
        m = self._loader(self.models_dir / map_id)
        if m.map_id != map_id:
            log.warning("map dir %r holds map.json map_id %r: serving it as %r",
                        map_id, m.map_id, map_id)
            m = dataclasses.replace(m, map_id=map_id)
        self.put(m)
        return m

    # --- access ------------------------------------------------------------------------
    def get(self, map_id: str) -> Map:
        with self._lock:
            m = self._maps.get(map_id)
        if m is None:
            raise MapNotFoundError(f"no map {map_id!r} is loaded", map_id=map_id)
        return m

    def put(self, m: Map) -> Map | None:
        """Serve ``m`` under its id; returns the map it replaced, if any."""
        with self._lock:
            old = self._maps.get(m.map_id)
            self._maps[m.map_id] = m
            self._failed.pop(m.map_id, None)
        return old

    def remove(self, map_id: str) -> Map:
        with self._lock:
            m = self._maps.pop(map_id, None)
        if m is None:
            raise MapNotFoundError(f"no map {map_id!r} is loaded", map_id=map_id)
        return m

    def snapshot(self) -> dict[str, Map]:
        with self._lock:
            return dict(self._maps)

    @property
    def failed(self) -> dict[str, str]:
        """Map directories that could not be loaded, with the reason."""
        with self._lock:
            return dict(self._failed)

    def __contains__(self, map_id: object) -> bool:
        with self._lock:
            return map_id in self._maps

    def __len__(self) -> int:
        with self._lock:
            return len(self._maps)

    # --- deletion ----------------------------------------------------------------------
    def delete(self, map_id: str) -> None:
        """Stop serving ``map_id`` and remove its directory (and build cache) from disk.

        The directory is first renamed to a hidden name (atomic; skipped at startup), then
        removed, so a crash midway never leaves a half-deleted map that looks loadable."""
        check_map_id(map_id)
        d = self.models_dir / map_id
        with self._lock:
            known = map_id in self._maps or map_id in self._failed
        if not known and not d.is_dir():
            raise MapNotFoundError(f"no map {map_id!r}", map_id=map_id)
        with self._lock:
            self._maps.pop(map_id, None)
            self._failed.pop(map_id, None)
        if d.is_dir():
            trash = self.models_dir / f".{map_id}.deleted-{uuid.uuid4().hex[:6]}"
            os.replace(d, trash)
            shutil.rmtree(trash, ignore_errors=True)
        shutil.rmtree(self.models_dir / f".{map_id}.work", ignore_errors=True)
