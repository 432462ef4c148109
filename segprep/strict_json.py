"""JSON every parser reads: a non-finite float (a diverged loss, a mean over nothing) is written as null, not as
Python's NaN / Infinity, which strict parsers (jq, JavaScript, Go, json.loads with parse_constant) refuse."""

from __future__ import annotations

import json
import math


def finite(value):
    """`value` with every non-finite float inside dicts, lists and tuples replaced by None."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite(v) for v in value]
    return value


def dumps(value, **kwargs) -> str:
    """json.dumps of `finite(value)`."""
    return json.dumps(finite(value), allow_nan=False, **kwargs)
