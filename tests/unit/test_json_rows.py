"""A batch's poses and references as JSON (`JsonRows`, orjson): each object reads back as exactly its values,
with the model's fields in order, as `json.dumps` of the model would."""

from __future__ import annotations

import json
import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from fleet.contract.wire import FAST_FIELDS, Pose, Reference
from fleet.observe.json_rows import JsonRows

NAMES = {model: [name for name, _ in fields] for model, fields in FAST_FIELDS.items()}
finite = st.floats(allow_nan=False, allow_infinity=False)


@given(st.lists(st.lists(finite, min_size=13, max_size=13), min_size=1, max_size=40))
def test_each_row_reads_back_as_its_values_exactly(rows: list[list[float]]) -> None:
    for model in (Pose, Reference):
        width = len(NAMES[model])
        values = np.array([row[:width] for row in rows])
        written = JsonRows(model).encode(values)
        assert len(written) == len(rows)
        for data, row in zip(written, values.tolist(), strict=True):
            read = json.loads(data)
            assert list(read) == NAMES[model]
            assert all(
                a == b and math.copysign(1.0, a) == math.copysign(1.0, b)  # -0.0 keeps its sign
                for a, b in zip(read.values(), row, strict=True)
            )
            assert JsonRows(model).encode_one(row) == data


def test_a_row_is_the_object_json_dumps_gives_of_the_model() -> None:
    values = (1.8e9 + 0.02, 1.5, -2.25, 0.3, 1.0, -0.125)
    pose = Pose(**dict(zip(NAMES[Pose], values, strict=True)))
    assert json.loads(JsonRows(Pose).encode(np.array([values]))[0]) == pose.model_dump()
    assert JsonRows(Pose).encode(np.array([values]))[0] == json.dumps(pose.model_dump()).encode()
    assert JsonRows(Reference).encode(np.empty((0, 13))) == []
