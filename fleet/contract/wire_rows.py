"""Many robots' poses or references encoded (or read) at once: one numpy pass instead of a call each.

A host of hundreds of robots puts a pose and a reference per robot per period; `encode_fields`
costs a bounds check and a `msgpack.packb` of a dict each time. A message of `FAST_FIELDS` is a
msgpack map of fixed keys, each value a float64 (`0xcb` and 8 big-endian bytes), so the bytes of
N messages are one structured array: the keys written once, the values as columns. Each row is
exactly `encode_fields`' payload (tested byte for byte); a row with a value out of bounds or not
finite goes through `encode_fields`, which raises the model's own error as it always did.
`RowDecoder` is the way back for a recorder: the values of a host's batch of payloads as one array,
each row `read_fields` of its payload (marked not good for one laid out otherwise or out of bounds).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from fleet.contract.wire import FAST_FIELDS, Message, encode_fields, read_fields
from fleet.core.arrays import Array

FLOAT64 = b"\xcb"
FIXMAP = 0x80
FIXSTR = 0xA0


class RowEncoder:
    """The payloads of `model` (a model of FAST_FIELDS) for rows of its values, in its fields' order."""

    def __init__(self, model: type[Message]) -> None:
        fields = FAST_FIELDS[model]
        if not 0 < len(fields) < 16 or any(len(name) > 31 for name, _ in fields):
            raise ValueError(f"{model.__name__} is not a fixmap of fixstr keys")
        self.model = model
        layout: list[tuple[str, str]] = [("map", "u1")]
        for n, (name, _) in enumerate(fields):
            layout += [(f"k{n}", f"S{len(name) + 2}"), (f"v{n}", ">f8")]
        self.dtype = np.dtype(layout)
        self.keys = [bytes([FIXSTR | len(name)]) + name.encode() + FLOAT64 for name, _ in fields]
        self.low = np.array([low for _, (low, _) in fields])
        self.high = np.array([high for _, (_, high) in fields])
        self.size = self.dtype.itemsize

    def encode(self, values: Array) -> list[bytes]:
        """One payload per row of `values` (rows × fields, float64)."""
        rows = len(values)
        packed = np.empty(rows, self.dtype)
        packed["map"] = FIXMAP | len(self.keys)
        for n, key in enumerate(self.keys):
            packed[f"k{n}"] = key
            packed[f"v{n}"] = values[:, n]
        data, size = packed.tobytes(), self.size
        payloads = [data[r * size : (r + 1) * size] for r in range(rows)]
        with np.errstate(invalid="ignore"):
            good = ((values >= self.low) & (values <= self.high)).all(axis=1)  # NaN fails both
        if not good.all():
            for r in np.flatnonzero(~good):
                payloads[r] = encode_fields(self.model, tuple(float(v) for v in values[r]))  # its error
        return payloads


ROWS_AT_ONCE = 32
"""Fewer payloads than this are read one by one: numpy's cost a call is more than theirs (measured)."""


class Rows(NamedTuple):
    """A batch of payloads read: their values (payloads × fields, float64) and, per payload, whether it was laid
    out as `encode_fields` writes it with every value within bounds (a row that was not holds no values)."""

    values: Array
    good: list[bool]


class RowDecoder:
    """The values of many payloads of `model` (a model of FAST_FIELDS) at once, each `read_fields` of it."""

    def __init__(self, model: type[Message]) -> None:
        self.model = model
        self.layout = RowEncoder(model)
        dtype = self.layout.dtype
        offsets = [dtype.fields[name][1] for name in dtype.names if name.startswith("v")]  # type: ignore[index,union-attr]
        value_bytes = [range(offset, offset + 8) for offset in offsets]
        self._values = np.array([b for field in value_bytes for b in field], np.intp)
        """The byte columns of a payload that hold its values, field after field."""
        self._fixed = np.setdiff1d(np.arange(self.layout.size), self._values)
        """Every other byte column: the map's header and the keys, the same in every payload."""
        template = np.zeros(1, dtype)
        template["map"] = FIXMAP | len(self.layout.keys)
        for n, key in enumerate(self.layout.keys):
            template[f"k{n}"] = key
        self._expected = np.frombuffer(template.tobytes(), np.uint8)[self._fixed]

    def read(self, payloads: Sequence[bytes]) -> Rows:
        """Per payload its values in the fields' order; a payload not laid out as `encode_fields` writes it, or with
        a value out of bounds, is not good (then `decode` says whether it is one at all)."""
        layout, count = self.layout, len(payloads)
        if count < ROWS_AT_ONCE or set(map(len, payloads)) != {layout.size}:  # few, or another layout
            width = len(layout.keys)
            read = [read_fields(self.model, payload) for payload in payloads]
            values = np.array([row if row is not None else (0.0,) * width for row in read], np.float64)
            return Rows(values.reshape(count, width), [row is not None for row in read])
        raw = np.frombuffer(b"".join(payloads), np.uint8).reshape(count, layout.size)
        good = (raw.take(self._fixed, axis=1) == self._expected).all(axis=1)  # the map's header and every key in place
        values = raw.take(self._values, axis=1).view(">f8").astype(np.float64)  # gathered: rows of big-endian floats
        with np.errstate(invalid="ignore"):
            good &= ((values >= layout.low) & (values <= layout.high)).all(axis=1)  # NaN fails both
        return Rows(values, good.tolist())
