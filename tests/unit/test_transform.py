import math

import numpy as np
import pytest

from fleet.core.transform import (
    InvalidTransform,
    TransformParams,
    decompose,
    derivatives,
    matrix,
    rotation,
    validate,
)


def test_example1_matrices_match_the_paper() -> None:
    f1 = matrix(TransformParams(0.0, 1.0, 2.0, 0.0))
    f2 = matrix(TransformParams(math.pi / 6, 1.0, 1.0, 0.0))
    np.testing.assert_allclose(f1, [[1.0, 0.0], [0.0, 2.0]])
    np.testing.assert_allclose(f2, [[math.sqrt(3) / 2, 0.5], [-0.5, math.sqrt(3) / 2]])


def test_paper_rotation_turns_clockwise_for_positive_phi() -> None:
    # R(φ) of eq. (2) rotates by −φ: +x goes towards −y.
    np.testing.assert_allclose(rotation(math.pi / 2) @ np.array([1.0, 0.0]), [0.0, -1.0], atol=1e-12)


@pytest.mark.parametrize(
    "params, reason",
    [
        (TransformParams(0, 0.0, 1, 0), "alpha"),
        (TransformParams(0, 1, -1, 0), "beta"),
        (TransformParams(0, 1, 1, 1), "gamma"),
        (TransformParams(float("nan"), 1, 1, 0), "finite"),
        (TransformParams(0, float("inf"), 1, 0), "finite"),
    ],
)
def test_invalid_transforms_are_refused_with_the_reason(params: TransformParams, reason: str) -> None:
    with pytest.raises(InvalidTransform, match=reason):
        validate(params)


def test_decompose_refuses_reflections_and_singular_matrices() -> None:
    with pytest.raises(InvalidTransform, match="det"):
        decompose(np.array([[1.0, 0.0], [0.0, -1.0]]))
    with pytest.raises(InvalidTransform, match="det"):
        decompose(np.zeros((2, 2)))


def test_decompose_of_example1_recovers_its_parameters() -> None:
    params = decompose(np.array([[math.sqrt(3) / 2, 0.5], [-0.5, math.sqrt(3) / 2]]))
    assert params.phi == pytest.approx(math.pi / 6)
    assert (params.alpha, params.beta, params.gamma) == pytest.approx((1.0, 1.0, 0.0), abs=1e-12)


def test_static_parameters_have_zero_derivatives() -> None:
    zero = TransformParams(0.0, 0.0, 0.0, 0.0)
    f, f1, f2 = derivatives(TransformParams(0.3, 1.2, 0.8, 0.1), zero, zero)
    np.testing.assert_allclose(f, matrix(TransformParams(0.3, 1.2, 0.8, 0.1)))
    assert not f1.any() and not f2.any()
