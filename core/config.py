"""Stage configs: each stage module owns a documented ``DEFAULT_CONFIG``; presets are
named partial overrides merged on top (hloc style). Unknown keys are rejected so a
typo in a preset or a request never passes silently.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any

from core.errors import InvalidInputError


def merge_config(default: Mapping[str, Any], override: Mapping[str, Any] | None,
                 where: str = "config") -> dict[str, Any]:
    """Deep-merge ``override`` onto a copy of ``default``; unknown keys raise."""
    out = copy.deepcopy(dict(default))
    for key, value in (override or {}).items():
        if key not in out:
            raise InvalidInputError(f"unknown option {where}.{key}; known: {sorted(out)}")
        if isinstance(out[key], dict) and isinstance(value, Mapping):
            out[key] = merge_config(out[key], value, f"{where}.{key}")
        elif isinstance(out[key], dict):
            raise InvalidInputError(f"{where}.{key} must be an object of options, "
                                    f"got {type(value).__name__}")
        else:
            out[key] = copy.deepcopy(value)
    return out


def overlay(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """A preset built on another: ``over`` deep-merged onto a copy of ``base``, new keys
    allowed (both are partial overrides of the stage defaults, checked when merged onto them)."""
    out = copy.deepcopy(dict(base))
    for key, value in over.items():
        if isinstance(out.get(key), dict) and isinstance(value, Mapping):
            out[key] = overlay(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out
