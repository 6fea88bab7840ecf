"""The closest approach of slots along a formation command, and `set_formation` refusing one that collides."""

from __future__ import annotations

from pathlib import Path

import pytest
from memory_zenoh import MemoryZenoh

from fleet.config import parse_config
from fleet.contract.keys import Keys
from fleet.core.formation import Formation
from fleet.core.hierarchy import LEADER, Label
from fleet.core.timeline import FormationCommand
from fleet.ops.operator import separation_refusal, set_formation
from fleet.ops.separation import closest_approach
from fleet.runtime.commands import CommandRejected

REPO = Path(__file__).resolve().parents[2]
EXAMPLE1 = (REPO / "configs" / "example1.toml").read_text()
T0 = 1.8e9


def with_change(level: int, **changes: float) -> tuple[float, Label | None, Label | None, float]:
    formation = parse_config(EXAMPLE1).formation()
    target = formation.timeline(level).target_at(T0).with_changes(**changes)
    formation.timeline(level).add(FormationCommand(T0 + 1.0, target, 3.0))
    approach = closest_approach(formation, T0, T0 + 4.0)
    return approach.distance_m, approach.first, approach.second, approach.at_s - T0


def test_the_closest_slots_of_the_config_and_along_a_transition() -> None:
    formation = parse_config(EXAMPLE1).formation()
    steady = closest_approach(formation, T0, T0 + 4.0)
    assert steady.distance_m == pytest.approx(1.5)  # followers 1.5 m apart sideways
    # Level 1 β from 2 to 0.2: the sub-leaders' slots 0.4 m from the leader's at the target.
    distance, first, second, at_s = with_change(1, beta=0.2)
    assert distance == pytest.approx(0.4) and {first, second} == {LEADER, Label(1, 0, 1)} and at_s == 4.0
    # β to 0.6 passes the leader and 2/2/2 0.98 m apart part-way through (closer than at the target).
    distance, first, second, at_s = with_change(1, beta=0.6)
    assert distance == pytest.approx(0.982, abs=1e-3) and {first, second} == {LEADER, Label(2, 2, 2)}
    assert 1.0 < at_s < 4.0


def test_a_leader_frame_level_is_checked_at_every_heading() -> None:
    text = EXAMPLE1.replace("gamma = 0.0 }\n\n[sim]", 'gamma = 0.0 }\nframe = "leader"\n\n[sim]')
    assert text != EXAMPLE1
    formation = parse_config(text).formation()
    assert closest_approach(formation, T0, T0).distance_m == pytest.approx(1.5)


def test_set_formation_refuses_a_colliding_command_and_sends_nothing() -> None:
    config = parse_config(EXAMPLE1.replace("max_omega_radps = 2.0", "max_omega_radps = 2.0\nmin_separation_m = 0.5"))
    network, keys = MemoryZenoh(), Keys("example1")
    with pytest.raises(CommandRejected, match=r"0/0/0 and 1/0/1 come 0\.400 m apart.*min_separation_m = 0\.5 m"):
        set_formation(config, network.session(), 1, {"beta": 0.2}, 1.0, 3.0, now_s=T0)  # type: ignore[arg-type]
    assert network.published(keys.formation(1)) == [], "a refused command is not sent"


def test_the_refusal_names_the_robots_and_only_comes_below_the_separation() -> None:
    config = parse_config(EXAMPLE1.replace("max_omega_radps = 2.0", "max_omega_radps = 2.0\nmin_separation_m = 0.5"))
    for beta, refused in [(0.2, True), (0.6, False), (0.25, False)]:  # 0.25: exactly 0.5 m at the target
        formation = config.formation()
        target = formation.timeline(1).target_at(T0).with_changes(beta=beta)
        refusal = separation_refusal(config, formation, 1, FormationCommand(T0 + 1.0, target, 3.0), T0)
        assert (refusal is not None) == refused, (beta, refusal)
    assert refusal is None


def test_undoing_a_conflict_is_no_conflict_and_a_new_one_beside_it_is() -> None:
    config = parse_config(EXAMPLE1.replace("max_omega_radps = 2.0", "max_omega_radps = 2.0\nmin_separation_m = 0.5"))

    def held() -> Formation:  # the fleet already holds level 1 β = 0.2 (forced, or sent straight on the wire)
        formation = config.formation()
        squeezed = formation.timeline(1).target_at(T0).with_changes(beta=0.2)
        formation.timeline(1).add(FormationCommand(T0 - 10.0, squeezed, 2.0))
        return formation

    restore = held().timeline(1).target_at(T0).with_changes(beta=2.0)
    assert separation_refusal(config, held(), 1, FormationCommand(T0 + 1.0, restore, 3.0), T0) is None
    squeeze2 = held().timeline(2).target_at(T0).with_changes(beta=0.3)
    refusal = separation_refusal(config, held(), 2, FormationCommand(T0 + 1.0, squeeze2, 3.0), T0)
    # Level 2's β alone would bring 2/1/1 and 2/1/2 0.45 m apart; with level 1 squeezed, 2/1/3 and 2/2/1 meet.
    assert refusal is not None and "2/1/3 and 2/2/1 come 0.400 m apart" in refusal
