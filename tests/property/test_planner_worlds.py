"""Randomised worlds in the one-process simulator with the formation planner on.

A leader drives a line at 1 m/s towards a gate: two walls (polygons, or rows of discs) with a gap of
random width and place; its followers sit at random offsets. Whether some formation shape can pass is
decided here by brute force, independently of the planner's search: every shape of the planner's
candidate grid held still, its slots' lateral offsets against the gap (the gate is straight and the
path runs through it square, so a held shape passes exactly when every slot fits the gap with its
clearance and the slots keep their separation).

- A shape fits with the planner's own clearances (its margin) and `SPARE_M` more: the fleet passes the
  gate, and ends on its nominal shape.
- No shape fits even the bare clearances (slots min_separation_m apart, half of it from the walls): no
  shape can pass; the leader stops short of the gate, says `blocked`, and every robot stays clear.
- In between either is right.
In every run: no two robots closer than min_separation_m, no robot nearer an obstacle than half of it,
and no deadlock (a robot stranded away from its slot while the leader is not blocked).
"""

from __future__ import annotations

import dataclasses

from gates import DURATION_S, GATE_X, SEPARATION_M, closest_pair_m, fits, random_config
from hypothesis import given, settings
from hypothesis import strategies as st

from fleet.core.planner.world_map import WorldMap
from fleet.ops.simulate import world_of
from sim.world import run


@settings(max_examples=70, deadline=None, derandomize=True)
@given(st.integers(0, 2**31 - 1))
def test_the_fleet_passes_where_a_shape_fits_and_stops_clear_where_none_does(seed: int) -> None:
    config, centre, half = random_config(seed)
    world = world_of(config)
    result = run(world, DURATION_S, 1.8e9)
    map_: WorldMap = world.world_map
    where = f"seed {seed}: gap centre {centre:.2f} m, half-width {half:.2f} m"
    assert closest_pair_m(result) >= SEPARATION_M - 1e-3, where
    edges, _ = map_.clearance_m(result.poses[:, :, 0], result.poses[:, :, 1])
    assert edges.min() >= SEPARATION_M / 2 - 1e-3, where
    last = result.decisions[-1].state if result.decisions else "clear"
    error = result.formation_error_m()[-1]
    blocked = last == "blocked"
    assert blocked or error.max() < 0.05, f"{where}: stranded, {error.max():.2f} m from its slot ({last})"
    if fits(config, centre, half, roomy=True):
        assert not blocked and result.poses[-1, :, 0].min() > GATE_X[1] + 1.0, f"{where}: a shape fits, but {last}"
    elif not fits(config, centre, half, roomy=False):
        assert blocked, f"{where}: no shape fits, yet {last}"
        assert result.poses[-1, :, 0].max() < GATE_X[0], where


def test_the_brute_force_sees_both_kinds_of_world() -> None:
    kinds = {fits(*random_config(seed), roomy=True) for seed in range(40)}
    assert kinds == {True, False}
    assert dataclasses.is_dataclass(world_of(random_config(0)[0]))
