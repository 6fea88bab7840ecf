"""Many robots' messages encoded at once (`RowEncoder`, a vectorised host's poses and references):
each row exactly the bytes `encode_fields` gives, and a bad row refused with the model's own error."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError

from fleet.contract.wire import FAST_FIELDS, MAX_SPEED_MPS, Pose, Reference, encode, encode_fields, read_fields
from fleet.contract.wire_rows import ROWS_AT_ONCE, RowDecoder, RowEncoder

NAMES = {model: [name for name, _ in fields] for model, fields in FAST_FIELDS.items()}
finite = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False)


@given(st.floats(min_value=1e9, max_value=4e9), st.lists(st.lists(finite, min_size=12, max_size=12), min_size=1))
def test_each_row_is_the_payload_encode_fields_packs(t_s: float, rows: list[list[float]]) -> None:
    for model in (Pose, Reference):
        values = np.array([[t_s, *row[: len(NAMES[model]) - 1]] for row in rows])
        payloads = RowEncoder(model).encode(values)
        assert len(payloads) == len(rows)
        for payload, row in zip(payloads, values.tolist(), strict=True):
            assert payload == encode_fields(model, tuple(row))
            assert payload == encode(model(**dict(zip(NAMES[model], row, strict=True))))


def test_a_negative_zero_keeps_its_sign_as_msgpack_packs_it() -> None:
    values = np.array([[1.7e9, -0.0, 0.0, -0.0, 0.0, -0.0]])
    assert RowEncoder(Pose).encode(values) == [encode_fields(Pose, tuple(values[0].tolist()))]


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, MAX_SPEED_MPS * 1.01])
def test_a_row_out_of_bounds_is_refused_as_the_model_refuses_it(bad: float) -> None:
    values = np.array([[1.7e9, 1.0, 2.0, 0.5, 0.2, 0.1], [1.7e9, 1.0, 2.0, 0.5, bad, 0.1]])  # v: a speed
    with pytest.raises(ValidationError) as refused:
        RowEncoder(Pose).encode(values)
    assert "v" in str(refused.value)


@pytest.mark.parametrize("count", [5, ROWS_AT_ONCE + 5])  # read one by one, and as one array
@pytest.mark.parametrize("with_int", [False, True])  # a payload of another length: the batch read one by one
def test_a_batch_read_at_once_is_each_payload_read_alone(count: int, with_int: bool) -> None:
    rows = np.array([[1.7e9 + k, 0.5 * k, -1.0, 0.25, 1.0, -0.125] for k in range(count)])
    payloads = RowEncoder(Pose).encode(rows)
    payloads[1] = payloads[1].replace(b"\xa1x", b"\xa1X")  # a key another sender spells otherwise
    bad = bytearray(payloads[2])
    bad[-23:-15] = np.array([MAX_SPEED_MPS * 2], ">f8").tobytes()  # v past its bound, the layout intact
    payloads[2] = bytes(bad)
    if with_int:
        payloads[-1] = msgpack.packb({"t": 1.7e9, "x": 1, "y": 2.0, "theta": 0.0, "v": 0.0, "omega": 0.0})
    values, good = RowDecoder(Pose).read(payloads)
    for payload, row, ok in zip(payloads, values.tolist(), good, strict=True):
        alone = read_fields(Pose, payload)
        assert ok == (alone is not None)
        assert not ok or tuple(row) == alone
    assert good == [True, False, False] + [True] * (count - 4) + [not with_int]
