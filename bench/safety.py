"""The safety layer's cost and its effect (docs/safety.md, issue 12).

- The filter per robot-step (`filter_command`) with 0, 5 and 20 neighbours, when nothing binds (the
  pass-through check) and when a barrier binds (the QP).
- Neighbours from the wire (`Neighbourhood`: the newest pose of every robot, refreshed and queried
  once a period by one robot) for fleets of 10 to 3000 robots at a fixed density (one per 4 m²):
  per period, what unpacking every pose costs and what validating and filtering the near ones costs.
- `filter_fleet` per step for 1000 robots: in formation (nothing binds, the kept Verlet list) and in a crowd.
- `fleet sim` throughput with safety on for 1000 robots (real-time factor), against safety off, in turn.
- Formation error of Example 1 with safety on and no conflict against safety off (must be equal).
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import math
import pstats
import time
from typing import Any

import benchlib
import numpy as np

from fleet.config import FleetConfig, load_config
from fleet.contract.keys import Keys
from fleet.contract.wire import Pose, encode
from fleet.core.safety import NeighbourList, SafetyLimits, filter_command, filter_fleet
from fleet.ops.simulate import simulate, world_of
from fleet.runtime.link import Counters
from fleet.runtime.safety_layer import Neighbourhood
from sim.world import run

LIMITS = SafetyLimits(min_separation_m=0.5, max_speed_mps=2.0, max_omega_radps=2.0)
T0 = 1.8e9
SIZES = {10: [9], 100: [9, 10], 1000: [9, 110], 3000: [9, 333]}
"""1 + 9 + 9·c robots: 10, 100, 1000, 3007."""


def best_of(fn, repeats: int = 5, inner: int = 200) -> float:  # type: ignore[no-untyped-def]
    """Seconds per call, the best of `repeats` batches of `inner` calls."""
    best = math.inf
    for _ in range(repeats):
        started = time.perf_counter()
        for _ in range(inner):
            fn()
        best = min(best, (time.perf_counter() - started) / inner)
    return best


def filter_cost() -> dict[str, dict[str, float]]:
    rng = np.random.default_rng(1)
    rows: dict[str, dict[str, float]] = {}
    for k in (0, 5, 20):
        angles = rng.uniform(0, 2 * math.pi, k)
        ring = np.column_stack((2.5 * np.cos(angles), 2.5 * np.sin(angles), rng.uniform(-3, 3, k)))
        free = best_of(lambda ring=ring: filter_command(0.0, 0.0, 0.0, 1.0, 0.1, ring, None, LIMITS))
        row = {"pass_through_us": round(free * 1e6, 1)}
        if k:
            near = ring.copy()
            near[0, :2] = (0.75, 0.0)  # one straight ahead, inside the range where its row binds
            assert filter_command(0.0, 0.0, 0.0, 1.0, 0.1, near, None, LIMITS).active
            bound = best_of(lambda near=near: filter_command(0.0, 0.0, 0.0, 1.0, 0.1, near, None, LIMITS))
            row["binding_us"] = round(bound * 1e6, 1)
        rows[str(k)] = row
    return rows


def neighbourhood_cost(sizes: list[int]) -> list[dict[str, float]]:
    """One robot's neighbourhood per period: every robot's newest pose arrives, refresh, query."""
    rows = []
    for n in sizes:
        side = math.ceil(math.sqrt(n))
        data = benchlib.fleet_dict(SIZES[n], rate_hz=50.0)
        config = FleetConfig.model_validate(data)
        keys = Keys(config.fleet.name)
        labels = config.robot_labels()
        xy = [(2.0 * (i % side), 2.0 * (i // side)) for i in range(len(labels))]
        payloads = [
            (keys.pose(lab), encode(Pose(t=T0, x=x, y=y, theta=0.0, v=1.0, omega=0.0)))
            for lab, (x, y) in zip(labels, xy, strict=True)
        ]
        me = len(labels) // 2
        hood = Neighbourhood(config, Counters())
        hood.around(me, *xy[me], T0)

        here = xy[me]

        def period(
            hood: Neighbourhood = hood,
            payloads: list = payloads,
            me: int = me,
            here: tuple[float, float] = here,  # type: ignore[type-arg]
        ) -> None:
            for key, payload in payloads:
                hood.offer_pose(key, payload, T0)
            hood.refresh(T0 + 0.01)
            hood.around(me, *here, T0 + 0.01)

        per_period = best_of(period, repeats=3, inner=max(3, 2000 // len(labels)))
        hood.validated = hood.unpacked = 0
        period()
        rows.append(
            {
                "robots": len(labels),
                "per_period_us": round(per_period * 1e6, 1),
                "per_robot_heard_us": round(per_period * 1e6 / len(labels), 2),
                "validated_per_period": hood.validated,
                "neighbours": len(hood.around(me, *xy[me], T0 + 0.01)[0]),
            }
        )
    return rows


def sim_throughput(sim_s: float, repeats: int = 3, profile: bool = False) -> dict[str, float]:
    """Real-time factor of `fleet sim` for 1000 robots in formation, safety on and off, each the best of
    `repeats` runs taken in turn (so both see the same load), and what the safety layer adds per step."""
    data = benchlib.fleet_dict([999], rate_hz=50.0, robot={"min_separation_m": 0.5})  # slots 2 m apart: no conflict
    configs = {on: FleetConfig.model_validate(data | {"safety": {"enabled": on}}) for on in (True, False)}
    for config in configs.values():
        simulate(config, config.period_s, time.time())  # set-up and caches
    best = {True: math.inf, False: math.inf}
    for _ in range(repeats):
        for on, config in configs.items():
            started = time.perf_counter()
            simulate(config, sim_s, time.time())
            best[on] = min(best[on], time.perf_counter() - started)
    if profile:
        profiler = cProfile.Profile()
        profiler.runcall(simulate, configs[True], sim_s, time.time())
        pstats.Stats(profiler).sort_stats("tottime").print_stats(15)
    steps = sim_s * configs[True].fleet.rate_hz
    return {
        "safety_on_real_time_factor": round(sim_s / best[True], 1),
        "safety_off_real_time_factor": round(sim_s / best[False], 1),
        "safety_us_per_step": round((best[True] - best[False]) / steps * 1e6, 1),
        "robots": benchlib.robots_of([999]),
        "sim_s": sim_s,
    }


def fleet_filter_cost(robots: int = 1000) -> dict[str, dict[str, float]]:
    """`filter_fleet` per step for `robots` on a square grid, with the simulator's kept `NeighbourList`:
    2 m apart in formation, sensing 3 m (nothing binds), and 1 m apart at random headings, sensing
    1.5 m (~9 neighbours each, nearly all bind: the QPs' cost)."""
    rng = np.random.default_rng(2)
    side = math.ceil(math.sqrt(robots))
    grid = np.array([(i % side, i // side) for i in range(robots)], dtype=np.float64)
    rows = {}
    cases = (("formation_2m", 2.0, 3.0, np.zeros(robots)), ("crowd_1m", 1.0, 1.5, None))
    for name, spacing_m, radius_m, headings in cases:
        theta = rng.uniform(-math.pi, math.pi, robots) if headings is None else headings
        states = np.column_stack((spacing_m * grid, theta))
        nominal = np.column_stack((np.full(robots, 1.0), np.full(robots, 0.1)))
        kept = NeighbourList(radius_m, 1.0)

        def step(s: np.ndarray = states, n: np.ndarray = nominal, r: float = radius_m, k: NeighbourList = kept) -> None:
            filter_fleet(s, n, LIMITS, r, neighbours=k)

        per_step = best_of(step, 3, 10)
        out = filter_fleet(states, nominal, LIMITS, radius_m)
        rows[name] = {
            "per_step_us": round(per_step * 1e6, 1),
            "per_robot_step_us": round(per_step * 1e6 / robots, 2),
            "active_fraction": round(float(np.mean(out.active)), 3),
        }
    return rows


def formation_error_equal() -> dict[str, float | bool]:
    config = load_config(benchlib.REPO / "configs" / "example1.toml")
    world = world_of(config)
    on = dataclasses.replace(world, safety=config.safety.limits(config.robot))
    a, b = run(on, 60.0, T0), run(world, 60.0, T0)
    assert a.closest_m is not None
    return {
        "identical_poses": bool(np.array_equal(a.poses, b.poses)),
        "max_error_on_m": round(float(a.formation_error_m()[-1].max()), 6),
        "max_error_off_m": round(float(b.formation_error_m()[-1].max()), 6),
        "closest_pair_m": round(float(np.min(a.closest_m)), 3),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sizes", default="10,100,1000,3000")
    parser.add_argument("--sim-s", type=float, default=10.0)
    parser.add_argument("--repeats", type=int, default=3, help="sim runs on and off, taken in turn; the best counts")
    parser.add_argument("--profile", action="store_true", help="cProfile one sim run with safety on (printed)")
    args = parser.parse_args()
    bench = benchlib.Run("safety")
    results: dict[str, Any] = {
        "filter_per_robot_step": filter_cost(),
        "neighbourhood": neighbourhood_cost([int(s) for s in args.sizes.split(",")]),
        "fleet_filter_1000": fleet_filter_cost(),
        "sim_1000": sim_throughput(args.sim_s, args.repeats, args.profile),
        "formation_error_no_conflict": formation_error_equal(),
    }
    f, sim = results["filter_per_robot_step"], results["sim_1000"]
    summary = (
        f"filter {f['0']['pass_through_us']}/{f['5']['pass_through_us']}/{f['20']['pass_through_us']} us "
        f"(0/5/20 neighbours, pass-through), {f['5']['binding_us']}/{f['20']['binding_us']} us binding; "
        f"sim 1000 robots {sim['safety_on_real_time_factor']}x RT with safety on "
        f"({sim['safety_off_real_time_factor']}x off, safety {sim['safety_us_per_step']} us a step); "
        f"no conflict identical: {results['formation_error_no_conflict']['identical_poses']}"
    )
    bench.finish(results, summary)


if __name__ == "__main__":
    main()
