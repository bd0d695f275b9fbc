"""What a run writes as JSON is plain JSON: no `NaN` or `Infinity`, which strict parsers refuse.

A number beyond the float range has no JSON spelling, and one does arise: a well-formed answer
whose poses are finite but near 1e308 (the parser accepts any finite number) has an L2 that
overflows to inf, and so does every mean over it. The files write such a value as null, the way
the job registry stores a job's metrics; the in-memory results keep the float.
"""
from __future__ import annotations

import json
import math
from typing import Any


def jsonable(value: Any) -> Any:
    """`value` as plain JSON data: numpy/torch scalars via `.item()`, non-finite floats as None."""
    if hasattr(value, "item") and callable(value.item) and not isinstance(value, (str, bytes)):
        value = value.item()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    return value


def dumps(value: Any, **kwargs: Any) -> str:
    """`json.dumps` of `jsonable(value)`, refusing anything that would still not be plain JSON."""
    return json.dumps(jsonable(value), allow_nan=False, **kwargs)
