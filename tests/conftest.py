"""The suite's two tiers: ``make test`` runs everything; ``make test-fast`` (``-m "not slow"``)
skips the tests marked ``slow``: every test that builds a map (directly, through the CLI or
through a fixture) and the few that run for seconds. A map build inside a test not marked slow
(its 3D features or its matcher) fails at once, so the fast tier stays free of map builds as
tests are added."""

from __future__ import annotations

import threading
from typing import Any

import pytest

import core.build.calibrate as _calibrate
import core.build.mapbuild as _mapbuild

_current = threading.local()  # is the running test (and its fixtures' setup) marked slow?


def _guard(module: Any, name: str) -> None:
    """Fail a test not marked slow when ``module.name`` (a map build's heavy stage) completes
    in it: a build that stops at its input checks (the stage raises) is fast and allowed, one
    that extracts the 3D features or trains a matcher is not."""
    real = getattr(module, name)

    def guarded(*args: Any, **kwargs: Any) -> Any:
        out = real(*args, **kwargs)
        if not getattr(_current, "slow", True):
            raise RuntimeError("this test builds a map: mark it @pytest.mark.slow (or use a "
                               "fixture declared with tests.tiers.builds_map) so that make "
                               "test-fast skips it")
        return out

    setattr(module, name, guarded)


_guard(_mapbuild, "features3d_stage")  # the build's 3D features
_guard(_mapbuild, "matcher_stage")  # a build resumed past its 3D features still trains
_guard(_calibrate, "train_matcher")  # the calibration's fold matcher


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item: pytest.Item) -> None:
    """Before the test's fixtures are set up (a session fixture builds on first use)."""
    _current.slow = item.get_closest_marker("slow") is not None


@pytest.hookimpl(trylast=True)
def pytest_runtest_teardown(item: pytest.Item) -> None:
    _current.slow = True  # outside a test (e.g. session teardown) nothing is refused


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Tests that use a fixture declared with tests.tiers.builds_map (or one that needs it)
    are slow."""
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        defs = info.name2fixturedefs.values() if info is not None else ()
        if any(getattr(d.func, "builds_map", False) for ds in defs for d in ds):
            item.add_marker(pytest.mark.slow)
