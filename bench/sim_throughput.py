"""Simulator throughput: robot-steps per second of `fleet sim`'s simulate() for 10 to 10000 robots.

Each size runs simulate() without a Recording (no MCAP) for a fixed simulated time at 50 Hz;
set-up (config, formation, start poses) is timed apart from the stepping. Real-time factor
= simulated seconds / wall seconds of the stepping.
"""

from __future__ import annotations

import argparse
import time

import benchlib

from fleet.config import FleetConfig
from fleet.ops.simulate import simulate

# 1 + 9 + 9·c2 (+ ...) robots: 10, 100, 1000, 10000.
SIZES = {10: [9], 100: [9, 10], 1000: [9, 110], 10000: [9, 10, 110]}


def measure(robots: int, sim_s: float, rate_hz: float) -> dict[str, float]:
    children = SIZES[robots]
    assert benchlib.robots_of(children) == robots
    started = time.perf_counter()
    data = benchlib.fleet_dict(children, rate_hz=rate_hz)
    config = FleetConfig.model_validate(data)
    config_s = time.perf_counter() - started
    # A tiny first run pays set-up (formation, start poses) and warms the caches.
    started = time.perf_counter()
    simulate(config, config.period_s, time.time())
    setup_s = time.perf_counter() - started
    config = FleetConfig.model_validate(data)  # a config keeps its start poses: a fresh one pays them again
    started = time.perf_counter()
    result = simulate(config, sim_s, time.time())
    wall_s = time.perf_counter() - started - setup_s  # the set-up is paid again inside
    steps = len(result.t_s)
    return {
        "robots": robots,
        "rate_hz": rate_hz,
        "sim_s": sim_s,
        "steps": steps,
        "config_s": round(config_s, 4),
        "setup_s": round(setup_s, 4),
        "wall_s": round(wall_s, 4),
        "robot_steps_per_s": round(robots * steps / wall_s),
        "real_time_factor": round(sim_s / wall_s, 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sizes", default="10,100,1000,10000")
    parser.add_argument(
        "--sim-s", type=float, default=20.0, help="simulated seconds per size (10000 robots: a quarter)"
    )
    parser.add_argument("--rate-hz", type=float, default=50.0)
    args = parser.parse_args()
    run = benchlib.Run("sim_throughput")
    rows = []
    for robots in (int(s) for s in args.sizes.split(",")):
        sim_s = args.sim_s if robots < 10000 else max(args.sim_s / 4, 1.0)
        rows.append(measure(robots, sim_s, args.rate_hz))
    summary = ", ".join(
        f"{r['robots']}: {r['robot_steps_per_s'] / 1e6:.2f} M robot-steps/s ({r['real_time_factor']:g}x RT)"
        for r in rows
    )
    run.finish({"sizes": rows}, summary)


if __name__ == "__main__":
    main()
