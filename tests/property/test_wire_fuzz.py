"""Any bytes, any msgpack structure: decoding yields a valid message or WireError, nothing else."""

import math

import msgpack
from hypothesis import given, settings
from hypothesis import strategies as st

from fleet.contract import wire
from fleet.contract.wire import (
    Batch,
    FormationMsg,
    Liveliness,
    Mission,
    Obstacle,
    Plan,
    Pose,
    Reference,
    Status,
    Teleop,
    Trace,
    WireError,
    decode,
    encode,
)

MODELS = [Pose, Reference, FormationMsg, Mission, Status, Teleop, Trace, Liveliness, Obstacle, Plan, Batch]
"""Every payload on the wire, and the liveliness message a recording holds."""
NOW = 1_800_000_000.0

leaves = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**63), 2**64 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=20),
    st.binary(max_size=20),
    st.just(NOW),
)
structures = st.recursive(
    leaves,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=6),
    max_leaves=20,
)


def fields_like(model: type) -> st.SearchStrategy[dict]:  # type: ignore[type-arg]
    """Maps with the model's own field names and hostile values: the near misses."""
    names = list(model.model_fields)
    return st.dictionaries(st.sampled_from(names), leaves, min_size=max(0, len(names) - 2), max_size=len(names))


def test_every_model_of_the_wire_is_fuzzed() -> None:
    assert set(wire.MODELS.values()) <= set(MODELS)


def check(model: type, payload: bytes) -> None:
    try:
        message = decode(model, payload)
    except WireError:
        return
    for value in message.model_dump().values():
        if isinstance(value, float):
            assert math.isfinite(value)
    assert decode(model, encode(message)) == message


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(MODELS), st.binary(max_size=200))
def test_random_bytes(model: type, payload: bytes) -> None:
    check(model, payload)


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(MODELS), structures)
def test_random_structures(model: type, data: object) -> None:
    check(model, msgpack.packb(data, use_bin_type=True))


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_near_misses(data: st.DataObject) -> None:
    model = data.draw(st.sampled_from(MODELS))
    check(model, msgpack.packb(data.draw(fields_like(model)), use_bin_type=True))
