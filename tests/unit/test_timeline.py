import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from fleet.core.timeline import FormationCommand, Timeline, min_jerk
from fleet.core.transform import InvalidTransform, TransformParams

BASE = TransformParams(0.0, 1.0, 2.0, 0.0)


def test_min_jerk_starts_and_ends_at_rest() -> None:
    assert min_jerk(0.0) == (0.0, 0.0, 0.0)
    assert min_jerk(1.0) == (1.0, 0.0, 0.0)
    s, ds, dds = min_jerk(0.5)
    assert s == pytest.approx(0.5) and ds == pytest.approx(1.875) and dds == pytest.approx(0.0)


def test_a_command_moves_the_named_level_from_its_start() -> None:
    timeline = Timeline(BASE)
    timeline.add(FormationCommand(10.0, TransformParams(0.0, 1.0, 1.0, 0.0), 4.0))
    assert timeline.at(9.99).value == BASE
    assert timeline.at(12.0).value.beta == pytest.approx(1.5)
    assert timeline.at(12.0).rate.beta == pytest.approx(-1.875 / 4.0)
    assert timeline.at(14.0).value.beta == pytest.approx(1.0)
    assert timeline.at(100.0).rate.beta == 0.0


def test_a_command_interrupting_a_transition_starts_from_where_the_level_is() -> None:
    timeline = Timeline(BASE)
    timeline.add(FormationCommand(0.0, TransformParams(0.0, 1.0, 1.0, 0.0), 4.0))
    timeline.add(FormationCommand(2.0, TransformParams(0.0, 3.0, 1.5, 0.0), 2.0))
    assert timeline.at(2.0).value.beta == pytest.approx(1.5)  # the first transition's midpoint
    assert timeline.at(2.0).value.alpha == pytest.approx(1.0)
    assert timeline.at(4.0).value.alpha == pytest.approx(3.0)


def test_arrival_order_does_not_matter() -> None:
    a = FormationCommand(1.0, TransformParams(0.2, 1.0, 1.0, 0.0), 2.0)
    b = FormationCommand(2.0, TransformParams(0.0, 2.0, 1.0, 0.5), 1.0)
    first, second = Timeline(BASE), Timeline(BASE)
    first.add(a), first.add(b)
    second.add(b), second.add(a)
    for t in np.linspace(0.0, 4.0, 41):
        assert first.at(t) == second.at(t)
    assert not first.add(a), "a repeated command is recognised as known"


def test_invalid_targets_cannot_become_commands() -> None:
    with pytest.raises(InvalidTransform):
        FormationCommand(0.0, TransformParams(0.0, 1.0, 1.0, 2.0), 1.0)
    with pytest.raises(ValueError, match="duration"):
        FormationCommand(0.0, BASE, -1.0)


def test_rate_estimator_follows_a_ramp_and_ignores_repeats() -> None:
    from fleet.core.estimation import RateEstimator

    estimator = RateEstimator(0.2)
    for k in range(200):
        rate = estimator.update(0.02 * k, 0.5 * 0.02 * k)  # a signal rising at 0.5 per second
    assert rate == pytest.approx(0.5, rel=1e-3)
    assert estimator.update(0.02 * 199, 99.0) == rate  # the same instant again changes nothing


@given(
    st.lists(st.tuples(st.floats(0.0, 10.0), st.floats(0.5, 2.0), st.floats(0.0, 3.0)), min_size=0, max_size=4),
    st.lists(st.floats(-1.0, 16.0), min_size=1, max_size=30),
)
def test_a_held_state_read_again_is_the_state_computed_afresh(
    commands: list[tuple[float, float, float]], times: list[float]
) -> None:
    """What `at` keeps while a level holds (before the first command, after one ends) is what a timeline
    that keeps nothing gives, read in any order, with commands arriving between the reads."""
    kept = Timeline(TransformParams(0.0, 1.0, 1.0, 0.0))
    for k, t in enumerate(sorted(times) + times):
        if k < len(commands):
            start, alpha, duration = commands[k]
            command = FormationCommand(start, TransformParams(0.1 * k, alpha, 1.0, 0.0), duration)
            kept.add(command)
        fresh = Timeline(kept.initial)
        for command in kept.commands:
            fresh.add(command)
        assert kept.at(t) == fresh.at(t)
