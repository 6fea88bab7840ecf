import numpy as np
import pytest

from fleet.core.tracking import (
    Gains,
    characteristic_coefficients,
    control,
    exponentially_stable,
    linearisation,
    tracking_error,
)
from fleet.core.virtual_leader import UnicyclePose


def ref(x: float, y: float, theta: float, v: float, omega: float) -> UnicyclePose:
    return UnicyclePose(*(np.asarray(value) for value in (x, y, theta, v, omega)))


def test_error_is_expressed_in_the_robot_frame() -> None:
    # A robot at the origin facing +y; the reference 1 m east is 1 m to its right: y_e = −1.
    error = tracking_error(0.0, 0.0, np.pi / 2, ref(1.0, 0.0, np.pi / 2, 1.0, 0.0))
    assert float(error.x_m) == pytest.approx(0.0, abs=1e-12)
    assert float(error.y_m) == pytest.approx(-1.0)


def test_on_the_reference_the_law_feeds_the_reference_forward() -> None:
    reference = ref(3.0, 4.0, 0.7, 1.3, -0.2)
    v, omega = control(tracking_error(3.0, 4.0, 0.7, reference), reference, Gains(2.0, 3.0, 4.0))
    assert float(v) == pytest.approx(1.3) and float(omega) == pytest.approx(-0.2)


def test_characteristic_coefficients_are_those_of_a() -> None:
    gains = Gains(1.3, 0.7, 2.1)
    for v, omega in [(1.0, 0.1), (0.0, 0.5), (2.0, 0.0), (0.0, 0.0)]:
        poly = np.poly(linearisation(v, omega, gains))
        np.testing.assert_allclose(poly[1:], characteristic_coefficients(v, omega, gains), rtol=1e-12, atol=1e-12)


def test_a_reference_at_rest_is_not_exponentially_stable() -> None:
    gains = Gains()
    assert not exponentially_stable(0.0, 0.0, gains)
    assert exponentially_stable(1.0, 0.0, gains) and exponentially_stable(0.0, 0.3, gains)
    assert np.max(np.linalg.eigvals(linearisation(0.0, 0.0, gains)).real) == pytest.approx(0.0, abs=1e-12)


def test_gains_must_be_positive() -> None:
    with pytest.raises(ValueError, match="ky"):
        Gains(1.0, 0.0, 1.0)
