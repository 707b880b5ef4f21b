"""The version is written once (core.__version__) and every surface reports it: the installed
package's metadata, ``scanloc --version``, GET /healthz and the committed OpenAPI document;
the licence named in pyproject.toml is the LICENSE file's."""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from importlib.metadata import version
from pathlib import Path

from fastapi.testclient import TestClient

from core import __version__

ROOT = Path(__file__).resolve().parent.parent


def test_installed_metadata_carries_the_version() -> None:
    assert version("scanloc") == __version__


def test_cli_prints_the_version() -> None:
    out = subprocess.run([sys.executable, "-m", "core.cli.main", "--version"],
                         capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == f"scanloc {__version__}"


def test_healthz_and_openapi_carry_the_version(tmp_path: Path) -> None:
    from app.main import create_app
    from app.settings import Settings

    app = create_app(Settings(models_dir=tmp_path))
    with TestClient(app) as client:
        assert client.get("/healthz").json() == {"status": "ok", "version": __version__}
        assert client.get("/openapi.json").json()["info"]["version"] == __version__
    committed = json.loads((ROOT / "openapi" / "openapi.json").read_text())
    assert committed["info"]["version"] == __version__


def test_licence_file_and_pyproject_agree() -> None:
    licence = (ROOT / "LICENSE").read_text()
    assert "Apache License" in licence
    assert "Version 2.0" in licence
    for pyproject in (ROOT / "pyproject.toml", ROOT / "client" / "pyproject.toml"):
        doc = tomllib.loads(pyproject.read_text())
        assert doc["project"]["license"] == {"text": "Apache-2.0"}, pyproject
