"""Poses and references written as JSON objects many at once, as a recorder writes a process's batch.

A recording holds each pose and reference as the JSON object `json.dumps` would give of the
model's fields. Written one at a time from a format string, each float's `repr` was the recorder's
largest cost: 5-7 µs a reference of 13 values on this project's 2-core machine (docs/benchmarks.md,
"Watching"). orjson (Rust; the shortest repr that reads back the same float) writes a batch's rows
as one array in a call; each row's text is then set into the object's keys with a bytes format,
which copies what orjson wrote: about a fifth of the cost. `json.loads` of a row gives back exactly
its values (tested): only the spelling of a few numbers differs from `repr`'s (2.5e-05 is 0.000025).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import orjson

from fleet.contract.wire import FAST_FIELDS, Message
from fleet.core.arrays import Array


class JsonRows:
    """The JSON objects of `model`'s (a model of FAST_FIELDS) values, its fields in order, a row each."""

    def __init__(self, model: type[Message]) -> None:
        names = [name for name, _ in FAST_FIELDS[model]]
        self.width = len(names)
        self._template = ("{" + ", ".join(f'"{name}": %s' for name in names) + "}").encode()

    def encode(self, values: Array) -> list[bytes]:
        """One object per row of `values` (rows × fields, every value a finite float64: bounds checked)."""
        if not len(values):
            return []
        text = orjson.dumps(np.ascontiguousarray(values, np.float64), option=orjson.OPT_SERIALIZE_NUMPY)
        template = self._template
        return [template % tuple(row.split(b",")) for row in text[2:-2].split(b"],[")]  # [[a,b],[c,d]]

    def encode_one(self, values: Sequence[float]) -> bytes:
        """The object of one message's values (finite floats)."""
        return self._template % tuple(orjson.dumps(list(values))[1:-1].split(b","))
