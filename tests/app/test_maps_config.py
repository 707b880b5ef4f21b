"""POST /maps' config: JSON Schema's integers include 32.0 (schemathesis found a schema-valid
"min_image_side": 32.0 answered 400)."""

from app.routes.maps import integral
from core.build.presets import build_config


def test_integral_floats_are_integers() -> None:
    doc = {"localize": {"min_image_side": 32.0, "focal_tolerance": 0.04},
           "matcher": {"coarse": {"max_splits": [255.0, 63]}}, "x": [1.5, True, None, "2.0"]}
    got = integral(doc)
    assert got == {"localize": {"min_image_side": 32, "focal_tolerance": 0.04},
                   "matcher": {"coarse": {"max_splits": [255, 63]}}, "x": [1.5, True, None, "2.0"]}
    assert isinstance(got["localize"]["min_image_side"], int)
    assert got["x"][1] is True  # booleans stay booleans
    build_config("fast", integral({"localize": {"min_image_side": 32.0}}))  # accepted
