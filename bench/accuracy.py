"""Accuracy against the ideal: formation error of `fleet launch` (one process per robot, over
zenoh) against `fleet sim`'s simulate() (one process, exact references) on the same config,
at several control rates.

Config: Example 1 (9 robots, start 0.58 m off their slots) with a 2 s ramp of the leader, so
nothing moves before the fleet sets off, and a formation change of both levels at 14 s over
4 s. Formation error of a robot at time t = distance from its position to its ideal slot, the
slot that `Formation.virtual_leaders` gives from the leader's path at t (what simulate() steers
to); the live fleet is sampled from the poses it publishes (interpolated to a 20 ms grid from
the mission's t0). Windows, in seconds after the start: convergence 0-12, transition 14-20,
steady 22-END. Ratio = live mean / ideal mean over the window.
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time
import tomllib
from collections import defaultdict
from pathlib import Path
from typing import Any

import benchlib
import numpy as np
import zenoh
from fleet_harness import CONFIGS, launched, write_config

from fleet.config import FleetConfig, load_config
from fleet.contract.wire import Mission, Pose, WireError, decode
from fleet.core.hierarchy import Label
from fleet.ops.simulate import simulate
from fleet.runtime.zenoh_session import open_session

GRID_S = 0.02
SCHEDULE = [
    {"at_s": 14.0, "level": 1, "transform": {"beta": 1.0, "phi": 0.3}, "duration_s": 4.0},
    {"at_s": 14.0, "level": 2, "transform": {"alpha": 1.5, "gamma": 0.3}, "duration_s": 4.0},
]
WINDOWS = {"convergence": (0.0, 12.0), "transition": (14.0, 20.0), "steady": (22.0, None)}


def ideal_slots(config: FleetConfig, t0: float, grid: np.ndarray) -> np.ndarray:
    """(T, N, 2) ideal slot of every robot at each grid time (seconds after t0)."""
    formation = config.formation()
    for level, command in config.schedule_commands(t0):
        formation.timeline(level).add(command)
    path = config.leader.build()
    slots = np.empty((len(grid), len(config.robot_labels()), 2))
    for k, elapsed in enumerate(grid):
        points, _ = formation.virtual_leaders(path.at(float(elapsed)), t0 + float(elapsed))
        slots[k] = points.position_m
    return slots


def live_run(config_path: Path, duration_s: float, log_dir: Path) -> tuple[float, dict[Label, np.ndarray]]:
    config = load_config(config_path)
    poses: dict[Label, list[tuple[float, float, float]]] = defaultdict(list)
    mission: list[float] = []
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).split("/")
        try:
            if parts[2] == "pose":
                pose = decode(Pose, sample.payload.to_bytes())
                with lock:
                    poses[Label.parse("/".join(parts[3:6]))].append((pose.t, pose.x, pose.y))
            elif parts[2] == "mission":
                with lock:
                    mission.append(decode(Mission, sample.payload.to_bytes()).t0)
        except (WireError, IndexError, ValueError):
            pass

    with launched(config_path, "--duration", str(duration_s), log_dir=log_dir) as launcher:
        with open_session(config.zenoh, wait_s=30.0) as session:
            session.declare_subscriber(f"fleet/{config.fleet.name}/**", on_sample)
            if launcher.wait(timeout=duration_s + 120.0) != 0:
                raise RuntimeError(f"fleet launch failed; logs in {log_dir}")
    if not mission:
        raise RuntimeError("never heard the mission start")
    return mission[0], {label: np.array(sorted(rows)) for label, rows in poses.items()}


def window_stats(errors: np.ndarray, grid: np.ndarray, start: float, end: float | None) -> dict[str, float]:
    mask = (grid >= start) & (grid <= (grid[-1] if end is None else end))
    chosen = errors[mask]  # (T, N)
    return {"mean_m": float(chosen.mean()), "max_m": float(chosen.max()), "p99_m": float(np.quantile(chosen, 0.99))}


def measure(rate_hz: float, duration_s: float, directory: Path) -> dict[str, Any]:
    base = tomllib.loads((CONFIGS / "example1.toml").read_text())
    config_path = write_config(directory, base, fleet={"rate_hz": rate_hz}, leader={"ramp_s": 2.0}, schedule=SCHEDULE)
    config = load_config(config_path)
    labels = config.robot_labels()
    grid = np.arange(0.0, duration_s - 1.0, GRID_S)
    # The ideal run.
    t0_sim = time.time()
    sim = simulate(config, duration_s, t0_sim)
    slots_sim = ideal_slots(config, t0_sim, grid)
    sim_xy = np.stack(
        [
            np.stack([np.interp(t0_sim + grid, sim.t_s, sim.poses[:, n, k]) for k in (0, 1)], -1)
            for n in range(len(labels))
        ],
        1,
    )
    error_sim = np.linalg.norm(sim_xy - slots_sim, axis=-1)
    # The live run.
    t0, poses = live_run(config_path, duration_s, directory / f"logs-{rate_hz:g}")
    slots_live = ideal_slots(config, t0, grid)
    missing = [str(label) for label in labels if label not in poses or len(poses[label]) < 10]
    if missing:
        raise RuntimeError(f"no poses from {missing}")
    live_xy = np.stack(
        [
            np.stack([np.interp(t0 + grid, poses[label][:, 0], poses[label][:, k]) for k in (1, 2)], -1)
            for label in labels
        ],
        1,
    )
    error_live = np.linalg.norm(live_xy - slots_live, axis=-1)
    row: dict[str, Any] = {"rate_hz": rate_hz, "duration_s": duration_s}
    for name, (start, end) in WINDOWS.items():
        ideal, live = window_stats(error_sim, grid, start, end), window_stats(error_live, grid, start, end)
        row[name] = {
            "ideal": ideal,
            "live": live,
            "ratio_mean": live["mean_m"] / ideal["mean_m"] if ideal["mean_m"] > 0 else None,
            "excess_mean_mm": 1e3 * (live["mean_m"] - ideal["mean_m"]),
        }
    benchlib.assert_gone(str(config_path))
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--rates", default="20,50,100")
    parser.add_argument("--duration", type=float, default=30.0)
    args = parser.parse_args()
    run = benchlib.Run("accuracy")
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-accuracy-") as tmp:
        for rate in (float(r) for r in args.rates.split(",")):
            rows.append(measure(rate, args.duration, Path(tmp)))
    summary = ", ".join(
        f"{r['rate_hz']:g} Hz: ratio convergence {r['convergence']['ratio_mean']:.2f}, "
        f"transition {r['transition']['ratio_mean']:.2f}, "
        f"steady excess {r['steady']['excess_mean_mm']:.1f} mm"
        for r in rows
    )
    run.finish({"rates": rows, "windows_s": WINDOWS}, summary)


if __name__ == "__main__":
    main()
