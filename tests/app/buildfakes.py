"""Build functions that misbehave, run by app.buildproc in its child process (tests)."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path
from typing import Any

from core.errors import SceneFormatError


def succeeds(scene_dir: str, out_dir: str, progress: Any, **kw: Any) -> None:
    progress("features3d: detecting", 0.5)
    Path(out_dir).mkdir(parents=True)
    (Path(out_dir) / "built").write_text(repr(sorted(kw)))


def scene_error(scene_dir: str, out_dir: str, progress: Any, **kw: Any) -> None:
    raise SceneFormatError("cameras.json images[3] lacks key 'K'")


def segfaults(scene_dir: str, out_dir: str, progress: Any, **kw: Any) -> None:
    progress("loading cloud", 0.0)
    os.kill(os.getpid(), signal.SIGSEGV)  # a native crash in a parser


def allocates(scene_dir: str, out_dir: str, progress: Any, **kw: Any) -> None:
    chunks = []
    while True:  # a corrupt LAS header's endless VLR loop
        chunks.append(bytearray(64 * 2**20))


def hangs(scene_dir: str, out_dir: str, progress: Any, **kw: Any) -> None:
    time.sleep(600)


def spins(scene_dir: str, out_dir: str, progress: Any, **kw: Any) -> None:
    while True:
        pass


def writes_a_big_file(scene_dir: str, out_dir: str, progress: Any, **kw: Any) -> None:
    Path(kw["work_dir"]).mkdir(parents=True, exist_ok=True)
    with open(Path(kw["work_dir"]) / "big.bin", "wb") as f:
        for _ in range(64):  # 64 MiB in one file
            f.write(b"\0" * 2**20)


def writes_many_files(scene_dir: str, out_dir: str, progress: Any, **kw: Any) -> None:
    work = Path(kw["work_dir"])
    work.mkdir(parents=True, exist_ok=True)
    for i in range(64):  # 1 MiB each, 64 MiB in all, then wait to be stopped
        (work / f"f{i}.bin").write_bytes(b"\0" * 2**20)
    time.sleep(30)


def lists_its_scene(scene_dir: str, out_dir: str, progress: Any, **kw: Any) -> None:
    Path(out_dir).mkdir(parents=True)
    (Path(out_dir) / "built").write_text(
        "\n".join(sorted(p.name for p in Path(scene_dir).iterdir())))
