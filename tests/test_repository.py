"""The repository itself: no machine paths in what is committed (README, docs, code, configs),
and the README stays a front door."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
# a path on the machine that wrote it: temporary dirs, this workspace, home directories
MACHINE_PATH = re.compile(r"(?<![\w.])/(?:tmp|work|root|Users)/|(?<![\w.])/home/(?!scanloc\b)")
# files that hold such paths on purpose: inputs of tests that check they are stripped or
# refused, and this test
ON_PURPOSE = {"tests/test_repository.py", "tests/bench/test_cameras_table.py",
              "tests/app/test_registry.py"}
TEXT = {".py", ".md", ".toml", ".txt", ".yml", ".yaml", ".json", ".sh", ".cfg", ".ini", ".conf",
        ""}


def _tracked() -> list[str]:
    try:
        out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                             check=True, timeout=60).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    return [f for f in out.splitlines() if Path(f).suffix in TEXT and f not in ON_PURPOSE
            and not f.endswith(".lock")]


def test_no_machine_paths_in_the_repository() -> None:
    hits = []
    for f in _tracked():
        path = ROOT / f
        if not path.is_file():
            continue
        try:
            text = path.read_text()
        except UnicodeDecodeError:
            continue
        hits += [f"{f}:{n}: {line.strip()}" for n, line in enumerate(text.splitlines(), 1)
                 if MACHINE_PATH.search(line)]
    assert not hits, "machine paths committed:\n" + "\n".join(hits[:40])


def test_readme_is_a_front_door() -> None:
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 300, f"README.md has {len(lines)} lines (at most 300: details in docs/)"
