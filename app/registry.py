"""The loaded maps, keyed by map id (= directory name under models_dir).

A ``Map`` is immutable and fully in memory once loaded, so swapping one in is a single
dictionary assignment under a lock: a query that already holds the old object finishes on
it, the next one gets the new map. Maps that fail validation at startup are skipped (and
listed in ``failed``) so the service still starts with the others.

``refresh`` brings the served maps in line with models_dir while the service runs (the map
poller of app/poller.py, also ``load_all`` at startup), so several processes can serve the
maps one builder writes: a new map directory is loaded, a changed one (another ``version`` in
map.json) is loaded and swapped in, one gone at two polls in a row is dropped. It only reads:
a replica on a read-only models volume works. Maps are published atomically (save_map
assembles a hidden sibling directory and exchanges it into place; hidden names are never
looked at), and every array file is checked against map.json's checksums, so a load sees one
complete version or fails; a directory still being copied in fails, is listed in ``failed``,
and is tried again once its files change. A failed new version leaves the old one serving.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import re
import shutil
import threading
import uuid
from collections.abc import Callable
from pathlib import Path

from core.errors import MapNotFoundError
from core.map.mapio import Map, check_map_id, load_map
from core.query.config import map_config

log = logging.getLogger(__name__)

Loader = Callable[[Path], Map]
# (the directory's inode, then (name, inode, size, mtime ns) of each of its entries, sorted)
Signature = tuple[int, tuple[tuple[str, int, int, int], ...]]
# an absolute path in an error message: '/' not preceded by a name character, then components
_ABSOLUTE_PATH = re.compile(r"(?<![\w.~-])/(?:[^\s'\"/:,()]+/)*([^\s'\"/:,()]+)")


def dir_signature(d: Path) -> Signature | None:
    """What ``refresh`` compares to see a map directory change, without reading a file: one
    ``scandir`` and one ``stat`` per entry. A new version exchanged into place, a file still
    being written or copied, a file replaced all change it. None when ``d`` is not a readable
    directory (gone meanwhile)."""
    try:
        ino = d.stat().st_ino
        with os.scandir(d) as it:
            entries = []
            for e in it:
                st = e.stat(follow_symlinks=False)
                entries.append((e.name, st.st_ino, st.st_size, st.st_mtime_ns))
    except OSError:
        return None
    return ino, tuple(sorted(entries))


def _meta_version(d: Path) -> str | None:
    """map.json's ``version``, or None when it cannot be read."""
    try:
        doc = json.loads((d / "map.json").read_text())
    except (OSError, ValueError):
        return None
    v = doc.get("version") if isinstance(doc, dict) else None
    return str(v) if v is not None else None


@dataclasses.dataclass(frozen=True)
class Refresh:
    """What one ``refresh`` changed: map ids loaded for the first time, re-loaded (a new
    version swapped in), dropped (their directory is gone), and failed (not loaded; an old
    version of a re-loaded one keeps serving)."""

    added: tuple[str, ...] = ()
    reloaded: tuple[str, ...] = ()
    dropped: tuple[str, ...] = ()
    failed: tuple[str, ...] = ()


def load_servable(map_dir: Path) -> Map:
    """``load_map``, and the config its queries will run with checked now (MapFormatError),
    so that a map no query could use is never served."""
    m = load_map(map_dir)
    map_config(m.meta["config"])
    return m


class MapRegistry:
    def __init__(self, models_dir: Path, loader: Loader | None = None) -> None:
        self.models_dir = Path(models_dir)
        self._loader = loader or load_servable
        self._maps: dict[str, Map] = {}
        self._failed: dict[str, str] = {}
        self._lock = threading.Lock()  # the three dictionaries: held for microseconds
        # one disk operation at a time (refresh, load, delete), so a poll never re-loads a
        # map that delete() is removing, nor loads the same new version twice at once
        self._disk = threading.Lock()
        self._seen: dict[str, Signature] = {}  # each map dir as it was at its last load
        self._absent: set[str] = set()  # map dirs that were missing at the last refresh
        self._dir_ok = True

    # --- loading -----------------------------------------------------------------------
    def load_all(self) -> None:
        """Load every map directory under models_dir (hidden directories are skipped)."""
        if not self.models_dir.is_dir():
            log.warning("models dir %s does not exist: no maps loaded", self.models_dir)
            return
        self.refresh()

    def refresh(self) -> Refresh:
        """Load new map directories, swap in changed ones, drop those gone at two calls in a
        row (a map dir exchanged by two renames, where the system cannot swap directories at
        once, is missing for a moment). Cheap when nothing changed: ``dir_signature`` of
        every map dir and nothing read; a changed signature with the served version in
        map.json (a copy, a touch) only reads map.json. Blocking: call it off the event
        loop. A models dir that cannot be listed changes nothing (logged once)."""
        with self._disk:
            try:
                dirs = {d.name: d for d in sorted(self.models_dir.iterdir())
                        if not d.name.startswith(".") and d.is_dir()}
            except OSError as e:
                if self._dir_ok:
                    log.warning("models dir %s cannot be listed (%s): maps unchanged",
                                self.models_dir, e)
                self._dir_ok = False
                return Refresh()
            self._dir_ok = True
            added: list[str] = []
            reloaded: list[str] = []
            failed: list[str] = []
            for name, d in dirs.items():
                self._absent.discard(name)
                sig = dir_signature(d)
                if sig is None or self._seen.get(name) == sig:
                    continue
                with self._lock:
                    old = self._maps.get(name)
                if old is not None and _meta_version(d) == old.version:
                    self._seen[name] = sig  # the served version, copied or touched
                    with self._lock:
                        self._failed.pop(name, None)
                    continue
                if self._load_dir(name, d, sig, old):
                    (added if old is None else reloaded).append(name)
                elif name in self.failed:
                    failed.append(name)
            return Refresh(tuple(added), tuple(reloaded), self._drop_missing(set(dirs)),
                           tuple(failed))

    def _load_dir(self, name: str, d: Path, sig: Signature, old: Map | None) -> bool:
        """Load ``d`` (signature ``sig`` before) and swap it in; on failure record why
        (``failed``) and keep ``old``. The signature is only kept when the directory did not
        change during the load: otherwise the next refresh looks again."""
        try:
            m = self._load(name)
        except Exception as e:  # one bad map must not stop the service
            reason = getattr(e, "message", None) or f"{type(e).__name__}: {e}"
            if dir_signature(d) != sig:  # changed while we read it: not its final state
                log.info("map dir %s changed while loading: trying again later", d)
                return False
            self._seen[name] = sig
            public = self._public_reason(reason, d)
            if old is None:
                log.error("skipping map %r in %s: %s", name, d, reason)
            else:
                public += f" (still serving version {old.version})"
                log.error("new version of map %r in %s not loaded, still serving version "
                          "%s: %s", name, d, old.version, reason)
            with self._lock:  # GET /maps shows it: no server paths there, only in the log
                self._failed[name] = public
            return False
        if dir_signature(d) == sig:
            self._seen[name] = sig
        else:  # a complete, checked version: serve it, but look again at the next refresh
            self._seen.pop(name, None)
        if old is None:
            log.info("loaded map %r version %s (%d 3D keypoints)", m.map_id, m.version,
                     m.n_keypoints)
        else:
            log.info("map %r version %s replaces version %s (%d 3D keypoints)", m.map_id,
                     m.version, old.version, m.n_keypoints)
        return True

    def _drop_missing(self, present: set[str]) -> tuple[str, ...]:
        """Forget map dirs missing now and at the last refresh; returns the maps dropped."""
        with self._lock:
            known = set(self._seen) | set(self._failed)
        dropped = []
        for name in sorted(known - present):
            if name not in self._absent:
                self._absent.add(name)
                continue
            self._absent.discard(name)
            self._seen.pop(name, None)
            with self._lock:
                m = self._maps.pop(name, None)
                self._failed.pop(name, None)
            if m is not None:
                dropped.append(name)
                log.warning("map %r (version %s) is no longer in %s: dropped", name,
                            m.version, self.models_dir)
        return tuple(dropped)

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
        with self._disk:
            d = self.models_dir / map_id
            sig = dir_signature(d)
            m = self._load(map_id)
            if sig is not None and dir_signature(d) == sig:
                self._seen[map_id] = sig  # the poller need not load it again
        return m

    def _load(self, map_id: str) -> Map:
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
        with self._disk:  # not while a refresh could load it again
            with self._lock:
                known = map_id in self._maps or map_id in self._failed
            if not known and not d.is_dir():
                raise MapNotFoundError(f"no map {map_id!r}", map_id=map_id)
            with self._lock:
                self._maps.pop(map_id, None)
                self._failed.pop(map_id, None)
            self._seen.pop(map_id, None)
            self._absent.discard(map_id)
            if d.is_dir():
                trash = self.models_dir / f".{map_id}.deleted-{uuid.uuid4().hex[:6]}"
                os.replace(d, trash)
                shutil.rmtree(trash, ignore_errors=True)
        shutil.rmtree(self.models_dir / f".{map_id}.work", ignore_errors=True)
