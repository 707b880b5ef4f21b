"""Write the service's OpenAPI document: ``python -m app.openapi_export openapi/openapi.json``.

Sorted keys, indent 2, trailing newline, so the checked-in file diffs cleanly. ``--check``
compares instead of writing and exits 1 when the file is out of date.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from app.main import create_app
from app.settings import Settings


def openapi_text() -> str:
    # explicit defaults: the document must not depend on the environment it is made in
    schema = create_app(Settings.model_construct()).openapi()
    return json.dumps(schema, sort_keys=True, indent=2, ensure_ascii=False) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m app.openapi_export", description=__doc__)
    p.add_argument("out", type=Path, help="output file, e.g. openapi/openapi.json")
    p.add_argument("--check", action="store_true", help="exit 1 if OUT differs, write nothing")
    a = p.parse_args(argv)
    text = openapi_text()
    if a.check:
        same = a.out.is_file() and a.out.read_text() == text
        if not same:
            print(f"{a.out} is out of date: run `make openapi`", file=sys.stderr)
        return 0 if same else 1
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
