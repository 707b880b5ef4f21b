"""The pipeline config: presets and the checks build_config applies to the merged options."""

from __future__ import annotations

import pytest

from core.errors import InvalidInputError
from core.presets import PRESETS, build_config


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_presets_build(preset: str) -> None:
    assert build_config(preset)["localize"]["min_probability"] == 0.5


@pytest.mark.parametrize("value", [0.3, 0.0, 0.4999, -1.0, 1.0, 2, float("nan"), True, "0.6"])
def test_min_probability_that_would_have_no_effect_is_refused(value: object) -> None:
    """Issue 12: the forest stops scoring a pair once its mean cannot exceed 0.5 (and the
    matcher keeps p > 0.5), so localize.min_probability below 0.5 silently did nothing."""
    with pytest.raises(InvalidInputError, match="min_probability"):
        build_config("fast", {"localize": {"min_probability": value}})


@pytest.mark.parametrize("value", [0.5, 0.6, 0.95])
def test_min_probability_from_one_half_up_is_kept(value: float) -> None:
    cfg = build_config("paper", {"localize": {"min_probability": value}})
    assert cfg["localize"]["min_probability"] == value


def test_a_section_replaced_by_a_non_object_is_refused():
    with pytest.raises(InvalidInputError, match=r"config\.pose must be an object"):
        build_config("fast", {"pose": 5})
    with pytest.raises(InvalidInputError, match=r"config\.matcher\.fine must be an object"):
        build_config("fast", {"matcher": {"fine": [1, 2]}})
