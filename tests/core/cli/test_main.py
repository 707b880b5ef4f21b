"""The command line: errors are one `scanloc: error: ...` line and exit 2; build-map options."""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

import pytest

from core.build.presets import PRESETS
from core.cli import main as cli


@pytest.fixture
def builds(monkeypatch: pytest.MonkeyPatch) -> list[dict[str, Any]]:
    """build-map's calls of core.build.mapbuild.build_map, which only records them."""
    import core.build.mapbuild

    calls: list[dict[str, Any]] = []

    class Report:
        def __init__(self) -> None:
            self.map_id = "m"

    def fake_build(scene: str, out: str, **kw: Any) -> Report:
        calls.append({"scene": scene, "out": out} | kw)
        return Report()

    monkeypatch.setattr(core.build.mapbuild, "build_map", fake_build)
    return calls


def one_error_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("scanloc: error: "), err
    assert "Traceback" not in err
    return lines[0]


@pytest.mark.parametrize(("config", "says"), [
    ("{not json", "not valid JSON"),
    ('{"pose": {"threshold_px": 6}', "not valid JSON"),
    ("[1, 2]", "JSON object"),
    ('"pose"', "JSON object"),
])
def test_build_map_bad_config_json_is_one_error_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], builds: list[dict[str, Any]],
        config: str, says: str) -> None:
    """Issue 12: invalid --config JSON printed a traceback."""
    rc = cli.main(["build-map", str(tmp_path / "scene"), "--out", str(tmp_path / "m"),
                   "--config", config])
    assert rc == 2
    assert says in one_error_line(capsys)
    assert builds == []


def test_build_map_config_errors_from_the_build_are_one_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = cli.main(["build-map", str(tmp_path / "scene"), "--out", str(tmp_path / "m"),
                   "--config", '{"nope": 1}'])
    assert rc == 2
    assert "unknown option config.nope" in one_error_line(capsys)


def test_build_map_defaults_to_the_fast_preset(tmp_path: Path,
                                               builds: list[dict[str, Any]]) -> None:
    """Issue 12: build-map defaulted to paper while the service (POST /maps) defaults to fast."""
    assert cli.parser().parse_args(["build-map", "s", "--out", "m"]).preset == "fast"
    assert cli.main(["build-map", str(tmp_path), "--out", str(tmp_path / "m"),
                     "--config", '{"pose": {"threshold_px": 6}}']) == 0
    assert builds[0]["preset"] == "fast"
    assert builds[0]["overrides"] == {"pose": {"threshold_px": 6}}
    assert cli.main(["build-map", str(tmp_path), "--out", str(tmp_path / "m"),
                     "--preset", "paper"]) == 0
    assert builds[1]["preset"] == "paper"
    assert builds[1]["overrides"] is None


def test_build_map_preset_choices_are_the_presets(capsys: pytest.CaptureFixture[str]) -> None:
    sub = next(a for a in cli.parser()._actions if a.dest == "cmd")
    preset = next(a for a in sub.choices["build-map"]._actions  # type: ignore[index]
                  if a.dest == "preset")
    assert list(preset.choices) == sorted(PRESETS)
    with pytest.raises(SystemExit) as e:
        cli.main(["build-map", "s", "--out", "m", "--preset", "best"])
    assert e.value.code == 2
    assert "invalid choice: 'best'" in capsys.readouterr().err


def test_localize_extreme_aspect_ratio_is_one_error_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The input error of core.query.localize.scale_query (issue 12: a 1024x1 image downscaled to
    the fast preset's 512 px) reaches the CLI as one line, not a cv2 traceback."""
    import cv2
    import numpy as np

    import core.map.mapio
    from core.build.presets import build_config

    class FakeMap:  # scale_query refuses the image before the map's arrays are used
        map_id, version = "m", "v"
        origin = np.zeros(3)
        meta: ClassVar[dict[str, Any]] = {"scene": {}, "config": build_config("fast")}

    monkeypatch.setattr(core.map.mapio, "load_map", lambda _: FakeMap())
    image = tmp_path / "q.png"
    cv2.imwrite(str(image), np.full((1, 1024, 3), 128, np.uint8))
    rc = cli.main(["localize", str(tmp_path / "m"), str(image), "--fx", "500", "--fy", "500",
                   "--cx", "0", "--cy", "0"])
    assert rc == 2
    assert "aspect ratio" in one_error_line(capsys)


def test_build_map_voxel_size_and_max_points_are_cloud_options(
        tmp_path: Path, builds: list[dict[str, Any]]) -> None:
    """Issue 13: a too-large cloud's error named --voxel-size, which build-map did not have."""
    assert cli.main(["build-map", str(tmp_path), "--out", str(tmp_path / "m"),
                     "--voxel-size", "0.02", "--max-points", "1000000"]) == 0
    assert builds[0]["overrides"] == {"cloud": {"voxel_size": 0.02, "max_points": 1000000}}
    assert cli.main(["build-map", str(tmp_path), "--out", str(tmp_path / "m"), "--config",
                     '{"pose": {"threshold_px": 6}, "cloud": {"max_points": 5}}',
                     "--voxel-size", "0.05"]) == 0
    assert builds[1]["overrides"] == {"pose": {"threshold_px": 6},
                                      "cloud": {"max_points": 5, "voxel_size": 0.05}}


def test_build_map_negative_voxel_size_is_one_error_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = cli.main(["build-map", str(tmp_path / "scene"), "--out", str(tmp_path / "m"),
                   "--voxel-size=-0.01"])
    assert rc == 2
    assert "cloud.voxel_size must be a positive number" in one_error_line(capsys)
