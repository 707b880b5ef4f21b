"""scanloc localize: --dist, intrinsics from the JPEG's EXIF, the intrinsics in the output."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from core.cli import main as cli
from core.query.localize import LocalizationResult
from tests.exif_util import app1, exif_tiff, with_exif


@pytest.fixture
def calls(monkeypatch: pytest.MonkeyPatch) -> list[dict[str, Any]]:
    """localize_image's calls (camera, distortion), on a fake map."""
    import core.map.mapio
    import core.query.localize

    seen: list[dict[str, Any]] = []

    class FakeMap:
        map_id, version = "m", "v"

    def fake(m: object, image: np.ndarray, camera: object, overrides: object = None,
             prior: object = None, distortion: object = None,
             intrinsics: str = "exact") -> LocalizationResult:
        seen.append({"camera": camera, "distortion": distortion, "intrinsics": intrinsics})
        return LocalizationResult(False, None, 0, 0, 0, 0, 0.0, "fake", {})

    monkeypatch.setattr(core.map.mapio, "load_map", lambda _: FakeMap())
    monkeypatch.setattr(core.query.localize, "localize_image", fake)
    return seen


def _jpeg(path: Path, exif: bytes | None) -> Path:
    data = cv2.imencode(".jpg", np.full((480, 630, 3), 90, np.uint8))[1].tobytes()
    path.write_bytes(data if exif is None else with_exif(data, exif))
    return path


def test_exif_focal_and_distortion(tmp_path: Path, calls: list[dict[str, Any]],
                                   capsys: pytest.CaptureFixture[str]) -> None:
    img = _jpeg(tmp_path / "q.jpg", app1(exif_tiff(False, orientation=1, f35=30)))
    rc = cli.main(["localize", str(tmp_path / "m"), str(img), "--dist=-0.2,0.05,0,0"])
    assert rc == 3  # the fake does not localize
    out = json.loads(capsys.readouterr().out)
    # the fake estimated nothing: the intrinsics as resolved, an EXIF focal approximate
    assert out["intrinsics"] == {"fx": 525.0, "fy": 525.0, "cx": 314.5, "cy": 239.5,
                                 "source": "exif_35mm", "dist": [-0.2, 0.05, 0.0, 0.0],
                                 "mode": "approximate"}
    assert calls[0]["camera"].fx == 525.0
    assert calls[0]["distortion"].tolist() == [-0.2, 0.05, 0.0, 0.0]
    assert calls[0]["intrinsics"] == "approximate"
    rc = cli.main(["localize", str(tmp_path / "m"), str(img), "--fx", "500", "--fy", "501"])
    out = json.loads(capsys.readouterr().out)
    assert out["intrinsics"]["source"] == "request"
    assert (out["intrinsics"]["fy"], calls[1]["distortion"]) == (501.0, None)
    assert calls[1]["intrinsics"] == "exact"
    rc = cli.main(["localize", str(tmp_path / "m"), str(img), "--intrinsics", "exact"])
    assert calls[2]["intrinsics"] == "exact"


def test_no_intrinsics_at_all_is_unknown(tmp_path: Path, calls: list[dict[str, Any]],
                                         capsys: pytest.CaptureFixture[str]) -> None:
    img = _jpeg(tmp_path / "q.jpg", None)
    cli.main(["localize", str(tmp_path / "m"), str(img)])
    out = json.loads(capsys.readouterr().out)
    assert out["intrinsics"]["mode"] == "unknown"
    assert out["intrinsics"]["source"] == "guess"
    assert calls[0]["intrinsics"] == "unknown"
    assert calls[0]["camera"].fx == 0.8 * 630


@pytest.mark.parametrize(("args", "words"), [
    (["--intrinsics", "exact"], "send fx and fy"),
    (["--intrinsics", "approximate"], "intrinsics=unknown"),
    (["--fx", "500"], "fy is missing"), (["--cx", "3"], "cy is missing"),
    (["--fx", "5", "--fy", "5", "--dist", "1,2,3"], "dist must be 4 or 5")])
def test_intrinsics_errors_are_one_line(tmp_path: Path, calls: list[dict[str, Any]],
                                        capsys: pytest.CaptureFixture[str], args: list[str],
                                        words: str) -> None:
    img = _jpeg(tmp_path / "q.jpg", None)
    rc = cli.main(["localize", str(tmp_path / "m"), str(img), *args])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert err[0].startswith("scanloc: error: ")
    assert words in err[0]
    assert "--fx" in err[0]
    assert not calls
