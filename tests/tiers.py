"""``builds_map``: declares a fixture that builds a map on first use; every test that uses it
(directly or through another fixture) is marked ``slow`` (tests/conftest.py)."""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

F = TypeVar("F", bound=Callable[..., object])


def builds_map(fixture_function: F) -> F:
    """Put under ``@pytest.fixture``: the tests using this fixture are slow."""
    fixture_function.builds_map = True  # type: ignore[attr-defined]
    return fixture_function
