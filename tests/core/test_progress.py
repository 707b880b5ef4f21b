"""core.progress: the console display (terminal bar vs plain lines) and the ETA."""

from __future__ import annotations

import io

import pytest

from core.progress import ConsoleProgress, eta_seconds, format_duration


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_eta_is_the_constant_rate_estimate() -> None:
    assert eta_seconds(30.0, 0.25) == pytest.approx(90.0)
    assert eta_seconds(30.0, 1.0) == 0.0
    assert eta_seconds(30.0, 0.01) is None  # too early to say
    assert eta_seconds(float("nan"), 0.5) is None
    assert [format_duration(s) for s in (None, 5.2, 125, 3725)] == ["--", "5s", "2m05s",
                                                                    "1h02m"]


def test_plain_lines_only_when_the_stage_changes_or_progress_advances() -> None:
    out = io.StringIO()
    p = ConsoleProgress(out, step=0.05)
    for i in range(100):
        p("training pairs", 0.3 + 0.4 * i / 100)
    p("matcher", 0.7)
    p("done", 1.0)
    lines = out.getvalue().splitlines()
    assert 8 <= len(lines) <= 12  # every 5 % of 40 %, plus the stage changes
    assert lines[0].startswith("[ 30.0%] training pairs")
    assert lines[-2].startswith("[ 70.0%] matcher")
    assert lines[-1].startswith("[100.0%] done")
    assert "\r" not in out.getvalue()


def test_terminal_redraws_one_line_per_stage() -> None:
    out = _Tty()
    p = ConsoleProgress(out, width=10)
    p("features3d", 0.1)
    p("features3d", 0.2)
    p("matcher", 0.5)
    p("done", 1.0)
    text = out.getvalue()
    assert text.count("\r") == 4
    assert text.count("\n") == 2  # a stage change keeps the finished line, and the end
    assert "[#####.....]  50.0% matcher" in text
    assert text.endswith("left\n")


def test_staged_progress_maps_stage_fractions_by_weight_and_never_goes_back() -> None:
    """Issue 30 item 2: the build's bar went back from 82.5 % to 70 % (the matcher search's
    last rung, then its final fit) and calibration, a third to two thirds of a build, spanned
    96 -> 98 %."""
    from core.progress import StagedProgress

    seen: list[tuple[str, float]] = []
    p = StagedProgress(lambda s, f: seen.append((s, f)), {"a": 10.0, "b": 30.0, "c": 60.0})
    assert p.spans == {"a": (0.0, 0.1), "b": (0.1, 0.4), "c": (0.4, 1.0)}
    p.report("a", "first", 0.5)
    p.stage("b")("second", 0.5)
    p.report("b", "second, again", 0.2)  # a stage that restarts holds the bar
    p.report("c", "third", 2.0)  # clamped to its stage
    assert [round(f, 6) for _, f in seen] == [0.05, 0.25, 0.25, 1.0]
    assert seen[2][0] == "second, again"
    with pytest.raises(KeyError, match="unknown stage"):
        p.stage("d")
    with pytest.raises(ValueError, match="weights"):
        StagedProgress(None, {"a": 0.0})
    quiet = StagedProgress(None, {"a": 1.0})
    quiet.report("a", "x", 0.3)
    assert quiet.last == 0.3
