"""Map ids: the one rule every map name follows (the CLI, the service's settings and
routes); plain Python, so settings import no numpy."""

import re

from core.errors import InvalidInputError

MAP_ID_RE = re.compile(r"\A[a-z0-9][a-z0-9_-]{0,63}\Z")  # \Z: `$` also matches before a final \n


def check_map_id(map_id: str) -> str:
    """Map ids are lower-case slugs: no separators, no '..', at most 64 characters."""
    if not isinstance(map_id, str) or not MAP_ID_RE.fullmatch(map_id):
        raise InvalidInputError(
            "map id must match [a-z0-9][a-z0-9_-]{0,63} (lower-case letters, digits, - and _)")
    return map_id
