"""Safe extraction of an uploaded scene archive (tar, tar.gz/.bz2/.xz, zip).

Refused: absolute paths, '..' components, backslashes or drive letters, links (symbolic or
hard), devices and FIFOs, more than ``max_files`` entries, more than ``max_bytes`` of
extracted data. Every member is checked before any of its data is written: a zip's whole
central directory (count and declared sizes) before the first file, a tar stream's member
header before its data, and the bytes are counted on the decompressed stream, so a
compression bomb stops at the limit. Only regular files and directories are written, with
default permissions.

The server only sniffs an upload's first bytes (``archive_kind``); ``unpack_scene`` runs in
the map build's own process (app.buildproc), under the job's limits.
"""

from __future__ import annotations

import bz2
import gzip
import lzma
import shutil
import stat
import tarfile
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import IO

from core.errors import InvalidInputError, SceneFormatError

_CHUNK = 1 << 20


@dataclass(frozen=True)
class Limits:
    max_bytes: int
    max_files: int


class ArchiveTooLargeError(InvalidInputError):
    """The archive has more entries or unpacks to more bytes than its limits."""

    code = "payload_too_large"


class _Budget:
    def __init__(self, limits: Limits) -> None:
        self.limits, self.bytes, self.files = limits, 0, 0

    def entry(self) -> None:
        self.files += 1
        if self.files > self.limits.max_files:
            raise ArchiveTooLargeError(
                f"archive has more than {self.limits.max_files} entries",
                max_files=self.limits.max_files)

    def spend(self, n: int) -> None:
        self.bytes += n
        if self.bytes > self.limits.max_bytes:
            raise ArchiveTooLargeError(
                f"archive unpacks to more than {self.limits.max_bytes} bytes",
                max_unpacked_bytes=self.limits.max_bytes)


class _CountingReader:
    """Read-only stream over a decompressor that stops a bomb once the budget is spent."""

    def __init__(self, raw: IO[bytes], budget: _Budget, slack: int) -> None:
        self.raw, self.budget, self.left = raw, budget, budget.limits.max_bytes + slack

    def read(self, n: int = -1) -> bytes:
        data = self.raw.read(n if n >= 0 else _CHUNK)
        self.left -= len(data)
        if self.left < 0:
            self.budget.spend(self.budget.limits.max_bytes + 1)
        return data


def safe_member_path(root: Path, name: str) -> Path | None:
    """Destination of archive member ``name`` under ``root``; None for the root itself."""
    if "\\" in name or "\x00" in name or (len(name) > 1 and name[1] == ":"):
        raise InvalidInputError(f"archive member has an unsafe name: {name!r}")
    p = PurePosixPath(name)
    if p.is_absolute() or ".." in p.parts:
        raise InvalidInputError(f"archive member escapes the scene directory: {name!r}")
    parts = [x for x in p.parts if x not in ("", ".")]
    if not parts:
        return None
    dst = root.joinpath(*parts)
    if not dst.resolve().is_relative_to(root.resolve()):
        raise InvalidInputError(f"archive member escapes the scene directory: {name!r}")
    return dst


def _file_target(root: Path, budget: _Budget, name: str, allowed: bool, is_dir: bool
                 ) -> Path | None:
    """Count member ``name`` and check it: ``allowed`` is False for links and special files.
    Its destination when it is a file to write; None for the root and for a directory (made
    here)."""
    budget.entry()
    if not allowed:
        raise InvalidInputError(f"archive member is a link or special file: {name!r}")
    dst = safe_member_path(root, name)
    if dst is None:
        return None
    if is_dir:
        dst.mkdir(parents=True, exist_ok=True)
        return None
    return dst


def _write(dst: Path, src: IO[bytes], budget: _Budget, declared: int) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    if dst.exists():
        raise InvalidInputError(f"archive has a duplicate member: {dst.name}")
    written = 0
    with open(dst, "wb") as f:
        while chunk := src.read(_CHUNK):
            written += len(chunk)
            if written > declared:
                raise InvalidInputError(f"archive member {dst.name} is larger than declared")
            budget.spend(len(chunk))
            f.write(chunk)


def _extract_zip(fileobj: IO[bytes], root: Path, budget: _Budget) -> None:
    try:
        with zipfile.ZipFile(fileobj) as zf:
            infos = zf.infolist()
            if len(infos) > budget.limits.max_files:
                budget.files = len(infos) - 1
                budget.entry()
            if sum(i.file_size for i in infos) > budget.limits.max_bytes:
                budget.spend(budget.limits.max_bytes + 1)
            for info in infos:
                kind = stat.S_IFMT(info.external_attr >> 16)  # 0: no Unix type recorded
                dst = _file_target(root, budget, info.filename,
                                   kind in (0, stat.S_IFREG, stat.S_IFDIR), info.is_dir())
                if dst is None:
                    continue
                with zf.open(info) as src:
                    _write(dst, src, budget, info.file_size)
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, NotImplementedError) as e:
        raise InvalidInputError(f"archive is not a valid (or is a truncated) zip file: {e}") from e


def _extract_tar(stream: IO[bytes], root: Path, budget: _Budget) -> None:
    try:
        with tarfile.open(fileobj=stream, mode="r|") as tf:
            for member in tf:
                dst = _file_target(root, budget, member.name,
                                   member.isfile() or member.isdir(), member.isdir())
                if dst is None:
                    continue
                if budget.bytes + member.size > budget.limits.max_bytes:
                    budget.spend(member.size)
                src = tf.extractfile(member)
                if src is None:  # isfile() members always have data; kept for the type
                    raise InvalidInputError(f"archive member has no data: {member.name!r}")
                _write(dst, src, budget, member.size)
    except (tarfile.TarError, EOFError, OSError, lzma.LZMAError, zlib.error) as e:
        raise InvalidInputError(f"archive is not a valid (or is a truncated) tar file: {e}") from e


def archive_kind(head: bytes) -> str | None:
    """'zip', 'tar.gz', 'tar.bz2', 'tar.xz' or 'tar' from a file's first 512 bytes; None when
    it is none of them (nothing is decompressed or parsed)."""
    if head.startswith((b"PK\x03\x04", b"PK\x05\x06")):
        return "zip"
    for magic, kind in ((b"\x1f\x8b", "tar.gz"), (b"BZh", "tar.bz2"),
                        (b"\xfd7zXZ\x00", "tar.xz")):
        if head.startswith(magic):
            return kind
    return "tar" if head[257:262] == b"ustar" else None


NOT_AN_ARCHIVE = "scene archive must be a tar (optionally gzip, bzip2 or xz compressed) or zip file"


def _decompressed(head: bytes, fileobj: IO[bytes]) -> IO[bytes] | None:
    """The tar stream of a (compressed) tar file; None if it is none of the known kinds.
    Closing a decompressor leaves ``fileobj`` open."""
    if head.startswith(b"\x1f\x8b"):
        return gzip.GzipFile(fileobj=fileobj, mode="rb")  # type: ignore[return-value]
    if head.startswith(b"BZh"):
        return bz2.BZ2File(fileobj)
    if head.startswith(b"\xfd7zXZ\x00"):
        return lzma.LZMAFile(fileobj)
    if head[257:262] == b"ustar":
        return fileobj
    return None


def extract_archive(fileobj: IO[bytes], dest: Path, limits: Limits) -> None:
    """Extract a tar/tar.gz/tar.bz2/tar.xz/zip stream into the empty directory ``dest``."""
    dest.mkdir(parents=True, exist_ok=True)
    head = fileobj.read(512)
    fileobj.seek(0)
    budget = _Budget(limits)
    if archive_kind(head) == "zip":
        _extract_zip(fileobj, dest, budget)
        return
    raw = _decompressed(head, fileobj)
    if raw is None:
        raise InvalidInputError(NOT_AN_ARCHIVE)
    # tar headers and padding add at most a few KiB per entry on top of the file data
    reader = _CountingReader(raw, budget, slack=1024 * (limits.max_files + 16))
    _extract_tar(reader, dest, budget)  # type: ignore[arg-type]


def scene_root_of(extracted: Path) -> Path:
    """The scene directory in an extracted archive: its root, or its single top directory."""
    if (extracted / "cameras.json").is_file():
        return extracted
    tops = [p for p in extracted.iterdir() if p.name != "__MACOSX"]
    if len(tops) == 1 and tops[0].is_dir() and (tops[0] / "cameras.json").is_file():
        return tops[0]
    raise SceneFormatError("archive holds no scene: cameras.json must be at its top level "
                           "or inside its single top-level directory")


def unpack_scene(archive: str | Path, dest: str | Path, limits: Limits) -> Path:
    """Extract the scene archive file ``archive`` into the new directory ``dest`` (removed
    again when anything fails) and return the scene directory in it (its root or its single
    top directory; the build that follows checks its training images). Raises
    InvalidInputError (its ArchiveTooLargeError past ``limits``) or SceneFormatError in
    words."""
    dest = Path(dest)
    try:
        with open(archive, "rb") as f:
            extract_archive(f, dest, limits)
        return scene_root_of(dest)
    except BaseException:
        shutil.rmtree(dest, ignore_errors=True)
        raise
