"""Safe extraction of scene archives: traversal, links, bombs."""

from __future__ import annotations

import io
import stat
import tarfile
import zipfile
from pathlib import Path

import pytest

from core.errors import InvalidInputError, SceneFormatError
from core.io.archive import (
    ArchiveTooLargeError,
    Limits,
    archive_kind,
    extract_archive,
    safe_member_path,
    scene_root_of,
)

BIG = Limits(max_bytes=10 << 20, max_files=100)


def tar_bytes(members: list[tuple[tarfile.TarInfo, bytes | None]], mode: str = "w:gz") -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode=mode) as tf:  # type: ignore[call-overload]
        for info, data in members:
            tf.addfile(info, io.BytesIO(data) if data is not None else None)
    return buf.getvalue()


def file_info(name: str, data: bytes) -> tuple[tarfile.TarInfo, bytes]:
    info = tarfile.TarInfo(name)
    info.size = len(data)
    return info, data


def link_info(name: str, target: str, kind: bytes) -> tuple[tarfile.TarInfo, None]:
    info = tarfile.TarInfo(name)
    info.type, info.linkname = kind, target
    return info, None


def zip_bytes(entries: dict[str, bytes], symlink: str | None = None) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in entries.items():
            zf.writestr(name, data)
        if symlink:
            info = zipfile.ZipInfo(symlink)
            info.external_attr = (stat.S_IFLNK | 0o777) << 16
            zf.writestr(info, "/etc/passwd")
    return buf.getvalue()


def extract(data: bytes, dest: Path, limits: Limits = BIG) -> None:
    extract_archive(io.BytesIO(data), dest, limits)


@pytest.mark.parametrize("mode", ["w", "w:gz", "w:bz2", "w:xz"])
def test_tar_kinds_extract(tmp_path: Path, mode: str) -> None:
    data = tar_bytes([file_info("scene/cameras.json", b"{}"), file_info("scene/images/a.png",
                                                                        b"png")], mode)
    extract(data, tmp_path / "x")
    assert (tmp_path / "x/scene/images/a.png").read_bytes() == b"png"
    assert scene_root_of(tmp_path / "x") == tmp_path / "x/scene"


def test_zip_extracts_and_root_level_scene(tmp_path: Path) -> None:
    extract(zip_bytes({"cameras.json": b"{}", "images/a.png": b"1", "dir/": b""}), tmp_path / "x")
    assert (tmp_path / "x/images/a.png").read_bytes() == b"1"
    assert scene_root_of(tmp_path / "x") == tmp_path / "x"


@pytest.mark.parametrize("name", ["/etc/passwd", "../evil", "scene/../../evil", "a/../../b",
                                  "..\\evil", "C:evil", "c:\\evil"])
def test_traversal_is_refused(tmp_path: Path, name: str) -> None:
    with pytest.raises(InvalidInputError):
        extract(tar_bytes([file_info(name, b"x")]), tmp_path / "t")
    with pytest.raises(InvalidInputError):
        extract(zip_bytes({name: b"x"}), tmp_path / "z")
    assert not (tmp_path / "evil").exists()


def test_safe_member_path() -> None:
    root = Path("/srv/x")
    assert safe_member_path(root, "./a/./b") == root / "a" / "b"
    assert safe_member_path(root, "./") is None
    with pytest.raises(InvalidInputError):
        safe_member_path(root, "a\x00b")


@pytest.mark.parametrize("kind", [tarfile.SYMTYPE, tarfile.LNKTYPE, tarfile.FIFOTYPE,
                                  tarfile.CHRTYPE])
def test_links_and_special_files_are_refused(tmp_path: Path, kind: bytes) -> None:
    data = tar_bytes([file_info("scene/cameras.json", b"{}"),
                      link_info("scene/cloud.ply", "/etc/passwd", kind)])
    with pytest.raises(InvalidInputError, match="link or special"):
        extract(data, tmp_path / "t")
    assert not (tmp_path / "t/scene/cloud.ply").exists()


def test_zip_symlink_is_refused(tmp_path: Path) -> None:
    with pytest.raises(InvalidInputError, match="link"):
        extract(zip_bytes({"cameras.json": b"{}"}, symlink="cloud.ply"), tmp_path / "z")


def test_compression_bombs_stop_at_the_limit(tmp_path: Path) -> None:
    small = Limits(max_bytes=1 << 20, max_files=100)
    zeros = b"\x00" * (8 << 20)  # 8 MiB of zeros compresses to a few KiB
    tgz = tar_bytes([file_info("scene/cloud.ply", zeros)])
    assert len(tgz) < 100_000
    with pytest.raises(ArchiveTooLargeError):
        extract(tgz, tmp_path / "t", small)
    zbomb = zip_bytes({"cloud.ply": zeros})
    assert len(zbomb) < 100_000
    with pytest.raises(ArchiveTooLargeError):
        extract(zbomb, tmp_path / "z", small)
    # many small files add up too
    many = tar_bytes([file_info(f"f{i}", b"x" * 300_000) for i in range(5)])
    with pytest.raises(ArchiveTooLargeError):
        extract(many, tmp_path / "m", small)


def test_zip_that_lies_about_sizes_is_refused(tmp_path: Path) -> None:
    data = bytearray(zip_bytes({"cloud.ply": b"\x00" * 100_000}))
    # shrink the declared uncompressed size in the central directory (offset 24 in the entry)
    cd = data.rfind(b"PK\x01\x02")
    data[cd + 24:cd + 28] = (10).to_bytes(4, "little")
    with pytest.raises((InvalidInputError, ArchiveTooLargeError)):
        extract(bytes(data), tmp_path / "z")


def test_too_many_entries(tmp_path: Path) -> None:
    data = tar_bytes([file_info(f"f{i}", b"") for i in range(20)])
    with pytest.raises(ArchiveTooLargeError, match="entries"):
        extract(data, tmp_path / "t", Limits(1 << 20, 10))


def test_duplicates_garbage_and_no_scene(tmp_path: Path) -> None:
    with pytest.raises(InvalidInputError, match="duplicate"):
        extract(tar_bytes([file_info("a", b"1"), file_info("a", b"2")]), tmp_path / "d")
    with pytest.raises(InvalidInputError, match="must be a tar"):
        extract(b"plain text, no archive", tmp_path / "g")
    with pytest.raises(InvalidInputError):
        extract(b"\x1f\x8b" + b"\x00" * 50, tmp_path / "gz")
    extract(tar_bytes([file_info("a/b/c.txt", b"1"), file_info("d/cameras.json", b"{}")]),
            tmp_path / "n")
    with pytest.raises(SceneFormatError):
        scene_root_of(tmp_path / "n")


def test_a_zip_with_too_many_entries_is_refused_before_any_is_written(tmp_path: Path) -> None:
    data = zip_bytes({f"f{i}": b"x" for i in range(20)})
    with pytest.raises(ArchiveTooLargeError, match="more than 10 entries"):
        extract(data, tmp_path / "z", Limits(1 << 20, 10))
    assert not any((tmp_path / "z").iterdir())


def test_archive_kind_from_the_first_bytes() -> None:
    assert archive_kind(zip_bytes({"a": b"1"})[:512]) == "zip"
    assert archive_kind(tar_bytes([file_info("a", b"1")])[:512]) == "tar.gz"
    assert archive_kind(tar_bytes([file_info("a", b"1")], "w")[:512]) == "tar"
    assert archive_kind(tar_bytes([file_info("a", b"1")], "w:xz")[:512]) == "tar.xz"
    assert archive_kind(b"hello") is None
