"""The formation planner's core: the map, the shapes, the path clock and the receding horizon.

Every schedule the planner returns is measured again here with `Formation.virtual_leaders` (the code
every robot runs), densely, not with the planner's own verdict."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fleet.config import FleetConfig, parse_config
from fleet.core.formation import Formation
from fleet.core.paths import Line, SpeedProfile
from fleet.core.planner.path_clock import PathClock
from fleet.core.planner.replanner import Decision, Replanner
from fleet.core.planner.shapes import Shapes
from fleet.core.planner.world_map import WorldMap
from fleet.core.timeline import Timeline
from fleet.ops.plan import plan

REPO = Path(__file__).resolve().parents[2]
CORRIDOR = (REPO / "configs" / "corridor.toml").read_text()
WALLS = (
    '[map]\nobstacles = [\n  { name = "north wall", points = [[25.0, 3.0], [45.0, 3.0], [45.0, 10.0], [25.0, 10.0]] },'
)


def corridor(half_gap_m: float = 3.0, extra: str = "") -> FleetConfig:
    text = CORRIDOR.replace("3.0], [45.0, 3.0]", f"{half_gap_m}], [45.0, {half_gap_m}]")
    text = text.replace("-3.0], [45.0, -3.0]", f"-{half_gap_m}], [45.0, -{half_gap_m}]")
    return parse_config(text + extra)


def replanner_of(config: FleetConfig) -> tuple[Formation, Replanner]:
    """A fresh formation (the timelines the commands go into) and the leader's planner for it."""
    formation = config.formation()
    nominal = [Timeline(level.transform.build()) for level in config.levels]
    return formation, Replanner(formation, nominal, config.planner_settings(), config.leader.build())


def walk(config: FleetConfig, world: WorldMap, duration_s: float) -> tuple[list[Decision], np.ndarray, np.ndarray]:
    """The planner's decisions over `duration_s`, and every slot (T, N, 2) and leader state every 0.05 s
    under the schedule they made, placed by the formation the robots use."""
    formation, replanner = replanner_of(config)
    decisions = []
    times = np.arange(0.0, duration_s, 0.05)
    slots, leaders = [], []
    for t in times:
        if replanner.due(t):
            decision = replanner.step(t, t, formation.timelines, world)
            replanner.apply(decision, t, t)
            for level, command in decision.commands:
                formation.timeline(level).add(command)
            decisions.append(decision)
        leader = replanner.leader(t)
        points, _ = formation.virtual_leaders(leader, t)
        slots.append(points.position_m)
        leaders.append((leader.x_m, leader.y_m, leader.v_mps))
    return decisions, np.array(slots), np.array(leaders)


def closest_pair_m(slots: np.ndarray) -> float:
    gaps = np.linalg.norm(slots[:, :, None, :] - slots[:, None, :, :], axis=-1)
    n = slots.shape[1]
    gaps[:, np.arange(n), np.arange(n)] = np.inf
    return float(gaps.min())


# ----- the map ----------------------------------------------------------------------------------
def test_map_discs_and_polygons() -> None:
    world = WorldMap.of([(5.0, 0.0, 1.0)], [[(10.0, 3.0), (30.0, 3.0), (30.0, 8.0), (10.0, 8.0)]], ["rock"])
    x, y = np.array([5.0, 5.0, 20.0, 20.0, 20.0]), np.array([1.5, 3.0, 2.5, 1.0, 5.0])
    assert world.blocked(x, y, 0.6).tolist() == [True, False, True, False, True]
    gaps, which = world.clearance_m(x, y)
    np.testing.assert_allclose(gaps, [0.5, 2.0, 0.5, 2.0, -2.0])
    assert which.tolist() == [0, 0, 1, 1, 1]
    assert world.name(0) == "rock" and world.name(1) == "polygon 0"
    owner, nearest = world.edge_points(np.array([20.0, 0.0]), np.array([2.0, 0.0]), 2.0)
    assert owner.tolist() == [0] and nearest.tolist() == [[20.0, 3.0]]


def test_map_equality_and_merge() -> None:
    a = WorldMap.of([(1.0, 2.0, 0.5)])
    b = WorldMap.of(polygons=[[(0.0, 0.0), (1.0, 0.0), (0.0, 1.0)]])
    assert a == WorldMap.of([(1.0, 2.0, 0.5)]) and a != b
    merged = a.merged(b)
    assert len(merged) == 2 and merged.blocked(np.array([0.2]), np.array([0.2]), 0.0).tolist() == [True]


def test_geojson_in_lon_lat_and_in_the_fleet_frame(tmp_path: Path) -> None:
    lat0, lon0 = -35.363261, 149.165230
    north = 10.0 / 6_378_137.0 * 180.0 / np.pi  # 10 m north, in degrees
    collection = {
        "type": "FeatureCollection",
        "features": [
            {
                "type": "Feature",
                "properties": {"radius_m": 2.0, "name": "tree"},
                "geometry": {"type": "Point", "coordinates": [lon0, lat0 + north]},
            },
            {
                "type": "Feature",
                "properties": {},
                "geometry": {
                    "type": "Polygon",
                    "coordinates": [[[lon0, lat0], [lon0, lat0 - north], [lon0 + north, lat0], [lon0, lat0]]],
                },
            },
        ],
    }
    path = tmp_path / "world.geojson"
    path.write_text(json.dumps(collection))
    config = parse_config(CORRIDOR.split("[map]")[0] + f'[map]\nfile = "{path}"\n')
    world = config.world_map
    np.testing.assert_allclose(world.discs_xyr_m, [[0.0, 10.0, 2.0]], atol=1e-6)
    assert world.names[0] == "tree" and len(world.polygons) == 1
    collection["frame"] = "fleet"
    collection["features"][0]["geometry"]["coordinates"] = [3.0, 4.0]
    path.write_text(json.dumps(collection))
    collection["features"][1]["geometry"]["coordinates"] = [[[0, 0], [1, 0], [0, 1], [0, 0]]]
    path.write_text(json.dumps(collection))
    world = parse_config(CORRIDOR.split("[map]")[0] + f'[map]\nfile = "{path}"\n').world_map
    np.testing.assert_allclose(world.discs_xyr_m, [[3.0, 4.0, 2.0]])


@pytest.mark.parametrize(
    ("table", "named"),
    [
        ("[map]\nobstacles = [{ points = [[0, 0], [1, 1], [1, 0], [0, 1]] }]", "map.obstacles[0].polygon"),
        ("[map]\nobstacles = [{ x = 1, y = 2 }]", "map.obstacles[0].disc.radius_m"),
        ('[map]\nfile = "no-such.geojson"', "map.file"),
        ("[planner]\nlevels = [{ beta = [2.0, 1.0] }]", "planner.levels[0]"),
        ("[planner]\nlevels = [{}, {}, {}]", "planner.levels"),
        ("[planner]\nhorizon_s = 1.0\nsample_s = 0.8", "planner: sample_s"),
        ("[planner]\nwhatever = 1", "planner.whatever"),
    ],
)
def test_bad_map_and_planner_tables_name_the_field(table: str, named: str) -> None:
    from fleet.config import ConfigError

    with pytest.raises(ConfigError) as error:
        parse_config(CORRIDOR.split("[map]")[0] + table)
    assert named in str(error.value)


def test_planning_is_on_with_a_map_or_a_planner_table_and_off_without() -> None:
    base = CORRIDOR.split("[map]")[0]
    assert not parse_config(base).planning
    assert parse_config(base + "[planner]\n").planning
    assert parse_config(base + "[map]\n").planning
    assert not parse_config(CORRIDOR.replace("[planner]\n", "[planner]\nenabled = false\n")).planning


# ----- shapes -----------------------------------------------------------------------------------
@pytest.mark.parametrize("frame", ["world", "leader"])
def test_shapes_place_the_slots_the_formation_places(frame: str) -> None:
    text = CORRIDOR.split("[map]")[0].replace(
        "[[levels]]\nchildren = 3", f'[[levels]]\nframe = "{frame}"\nparents = [0, 1, 1]\nchildren = 3'
    )
    config = parse_config(text)
    formation, shapes = config.formation(), Shapes(config.formation())
    rng = np.random.default_rng(1)
    for _ in range(5):
        state = Line(*rng.uniform(-5, 5, 3), SpeedProfile(1.0)).at(float(rng.uniform(1, 4)))
        points, _ = formation.virtual_leaders(state, 0.0)
        params = [np.array([[*level.transform.build().as_array()]]) for level in config.levels]
        slots = shapes.slots(
            np.array([[state.x_m, state.y_m]]), np.array([state.theta_rad]), params, np.arange(len(shapes))
        )
        np.testing.assert_allclose(slots[0], points.position_m, atol=1e-12)


def test_a_shape_costs_nothing_at_nominal_and_more_the_further_it_moves_slots() -> None:
    config = corridor()
    shapes = Shapes(config.formation())
    nominal = config.levels[0].transform.build()
    costs = shapes.cost(1, np.array([nominal.as_array(), [0.0, 1.0, 1.5, 0.0], [0.0, 1.0, 1.0, 0.0]]), nominal)
    assert costs[0] == pytest.approx(0.0) and 0.0 < costs[1] < costs[2]


# ----- the path clock ---------------------------------------------------------------------------
def test_the_path_clock_stops_and_goes_smoothly() -> None:
    clock = PathClock()
    path = Line(0.0, 0.0, 0.0, SpeedProfile(1.0))
    clock.change(5.0, 0.0, 2.0)
    clock.change(10.0, 1.0, 2.0)  # planned ahead: the clock answers for the times between
    assert clock.tau(3.0) == pytest.approx(3.0)
    assert clock.tau(7.0) == pytest.approx(6.0) and clock.tau(9.0) == pytest.approx(6.0)
    assert clock.tau(13.0) == pytest.approx(8.0)
    times = np.linspace(0.5, 14.0, 27001)
    states = [clock.state(path, t) for t in times]
    x, v = np.array([s.x_m for s in states]), np.array([s.v_mps for s in states])
    dv = np.array([s.dv_mps2 for s in states])
    np.testing.assert_allclose(np.gradient(x, times), v, atol=1e-5)
    np.testing.assert_allclose(np.gradient(v, times), dv, atol=1e-4)
    with pytest.raises(ValueError):
        clock.change(20.0, 1.5, 1.0)


def test_a_resumed_path_clock_carries_on_from_its_place_from_rest() -> None:
    """A restarted leader's clock: path time 6 s at mission time 20 s, from rest up to rate 1 over 2 s."""
    clock = PathClock.resumed(20.0, 6.0, 1.0, 2.0)
    assert clock.tau(20.0) == pytest.approx(6.0) and clock.rate(20.0) == (0.0, 0.0)
    assert clock.tau(22.0) == pytest.approx(7.0), "half the ramp's time: a min-jerk ramp from 0 to 1"
    assert clock.rate(22.0)[0] == 1.0 and clock.tau(25.0) == pytest.approx(10.0)


# ----- the receding horizon ---------------------------------------------------------------------
def test_the_corridor_fits_and_the_nominal_shape_comes_back() -> None:
    config = corridor()
    decisions, slots, _ = walk(config, config.world_map, 75.0)
    gaps, _ = config.world_map.clearance_m(slots[..., 0], slots[..., 1])
    clearance = config.planner_settings().clearances
    assert gaps.min() >= clearance.obstacle_m
    assert closest_pair_m(slots) >= clearance.separation_m
    assert slots[-1, :, 0].min() > 45.0  # every slot through
    assert any(d.state == "reshaping" for d in decisions) and any(d.state == "returning" for d in decisions)
    assert all(d.state != "blocked" for d in decisions)
    nominal, _ = config.formation().virtual_leaders(config.leader.build().at(74.95), 74.95)
    np.testing.assert_allclose(slots[-1], nominal.position_m, atol=1e-9)


def test_a_gap_the_leader_cannot_pass_stops_it_short_and_says_why() -> None:
    config = corridor(half_gap_m=0.4)
    decisions, slots, leaders = walk(config, config.world_map, 40.0)
    blocked = [d for d in decisions if d.state == "blocked"]
    assert blocked and "no formation shape passes" in blocked[-1].reason and "robot 0/0/0" in blocked[-1].reason
    gaps, _ = config.world_map.clearance_m(slots[..., 0], slots[..., 1])
    assert gaps.min() >= config.planner_settings().clearances.obstacle_m
    assert leaders[-1, 2] == pytest.approx(0.0, abs=1e-9)  # at rest
    assert leaders[-1, 0] < 25.0 - config.planner_settings().clearances.obstacle_m


def test_a_blocked_leader_drives_on_when_the_way_opens() -> None:
    config = corridor()
    rock = WorldMap.of([(20.0, 0.0, 1.0)], names=["rock"])
    formation, replanner = replanner_of(config)
    states = []
    for t in np.arange(0.0, 60.0, 0.5):
        world = rock if t < 30.0 else WorldMap()
        decision = replanner.step(t, t, formation.timelines, world)
        replanner.apply(decision, t, t)
        states.append(decision.state)
        assert replanner.leader(t).x_m < 20.0 - 1.0 - 0.55 or t >= 30.0
    assert "blocked" in states[:60] and states[-1] == "clear"
    assert replanner.leader(59.5).v_mps == pytest.approx(1.0)


def test_an_obstacle_close_ahead_of_a_sub_leader_is_passed_by_reshaping_at_rest() -> None:
    config = corridor()
    rock = WorldMap.of([(13.0, 4.0, 0.8)], names=["rock"])
    formation, replanner = replanner_of(config)
    slots = []
    decisions = []
    for t in np.arange(0.0, 40.0, 0.05):
        world = rock if t >= 10.0 else WorldMap()
        if replanner.due(t):
            decision = replanner.step(t, t, formation.timelines, world)
            replanner.apply(decision, t, t)
            for level, command in decision.commands:
                formation.timeline(level).add(command)
            decisions.append(decision)
        points, _ = formation.virtual_leaders(replanner.leader(t), t)
        slots.append(points.position_m)
    slots_a = np.array(slots)
    after = np.arange(0.0, 40.0, 0.05) >= 10.0
    gaps, _ = rock.clearance_m(slots_a[after, :, 0], slots_a[after, :, 1])
    assert gaps.min() >= config.planner_settings().clearances.obstacle_m
    assert closest_pair_m(slots_a) >= config.robot.min_separation_m
    assert any("reshaping at rest" in d.reason for d in decisions)
    assert slots_a[-1, :, 0].min() > 15.0  # through


def test_fleet_plan_reports_each_transition_and_no_conflict() -> None:
    config = corridor()
    report = plan(config, 70.0, config.world_map)
    assert report.transitions and not report.conflict and not report.blocked
    assert all(t.clearance_m >= 0.55 - 1e-9 and t.separation_m >= 0.5 for t in report.transitions)
    assert {t.level for t in report.transitions} <= {1, 2}
    blocked = plan(corridor(half_gap_m=0.4), 40.0, corridor(half_gap_m=0.4).world_map)
    assert blocked.blocked and not blocked.transitions
