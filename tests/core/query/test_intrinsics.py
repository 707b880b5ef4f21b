"""core.query.intrinsics: implausible focal lengths are refused, naming the field."""

from __future__ import annotations

import pytest

from core.errors import InvalidInputError
from core.query.intrinsics import FOCAL_OVER_SIDE, check_focal, resolve_query_camera


@pytest.mark.parametrize(("fx", "fy", "field"), [
    (5e-324, 5e-324, "fx"), (1.3e308, 1.3e308, "fx"), (1e12, 1e12, "fx"),
    (525.0, float("inf"), "fy"), (525.0, 2000.0, "fy"), (31.9, 31.9, "fx")])
def test_implausible_focal_is_refused(fx: float, fy: float, field: str) -> None:
    with pytest.raises(InvalidInputError) as e:
        resolve_query_camera(640, 480, fx, fy)
    assert e.value.details["field"] == field


def test_plausible_focal_range_is_kept() -> None:
    lo, hi = (f * 640 for f in FOCAL_OVER_SIDE)
    for f in (lo, 525.0, hi):
        check_focal(f, f, 640, 480)
    intr, mode = resolve_query_camera(640, 480, 525.0, 525.0)
    assert (intr.camera.fx, mode) == (525.0, "exact")


def test_guessed_and_exif_focal_are_not_checked_against_the_request() -> None:
    intr, mode = resolve_query_camera(640, 480)  # no focal at all: the guess
    assert mode == "unknown"
    assert intr.source == "guess"
