"""The pipeline config: presets and the checks build_config applies to the merged options."""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import Any

import pytest

from core.build.presets import PRESETS, STAGE_DEFAULTS, build_config
from core.errors import InvalidInputError


def _leaves(d: Mapping[str, Any], path: tuple[str, ...] = ()
            ) -> Iterator[tuple[tuple[str, ...], Any]]:
    for k, v in d.items():
        if isinstance(v, Mapping):
            yield from _leaves(v, (*path, k))
        else:
            yield (*path, k), v


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_a_preset_sets_exactly_its_options_over_the_defaults(preset: str) -> None:
    cfg = build_config(preset)
    assert sorted(cfg) == sorted(STAGE_DEFAULTS)
    said = dict(_leaves(PRESETS[preset]))
    for path, value in _leaves(cfg):
        default = STAGE_DEFAULTS
        for k in path:
            default = default[k]
        assert value == said.get(path, default), (preset, path)


def test_demo_is_fast_with_one_point_matcher_grids() -> None:
    """Issue 34: `demo` was built by a shallow merge that dropped fast's `search: halving`."""
    fast, demo = build_config("fast"), build_config("demo")
    assert {k: v for k, v in demo.items() if k != "matcher"} == \
        {k: v for k, v in fast.items() if k != "matcher"}
    assert demo["matcher"]["search"] == fast["matcher"]["search"] == "halving"
    for stage, grids in (("coarse", ("max_splits", "positive_weight")),
                         ("fine", ("n_trees", "max_splits", "positive_weight"))):
        assert all(len(demo["matcher"][stage][g]) == 1 for g in grids)
        assert demo["matcher"][stage]["builder"] == "binned"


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
