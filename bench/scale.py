"""Scale: how many robots this machine carries at 50 Hz, with CPU, memory and start-up time.

Each case launches a fleet (`fleet launch`, sim bridges) of 1 leader, 3 sub-leaders and c
followers each, either one `fleet agent` process per robot (the real shape) or `fleet host`
processes of several robots each (`[fleet] robots_per_process`), and measures:
- start-up: from `fleet launch` being started to the leader's mission t0 (it sets off once
  every robot's liveliness token is seen);
- missed control periods over a window of steady running: the increase of each robot's
  Status.missed_periods over the window, divided by the periods in it (window × rate);
- CPU: utime + stime of every process of the fleet (launcher, router, agents or hosts) over
  the window, as a share of one core, and per robot;
- memory: proportional set size (Pss, so shared pages are split) of those processes, per robot.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import benchlib
import zenoh
from fleet_harness import launched, processes_mentioning, write_config

from fleet.config import load_config
from fleet.contract.wire import Mission, RobotState, Status, WireError, decode
from fleet.runtime.zenoh_session import open_session

TICKS = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pids: list[int]) -> float:
    total = 0
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            total += int(fields[11]) + int(fields[12])  # utime, stime
        except (OSError, IndexError):
            pass
    return total / TICKS


def pss_mb(pids: list[int]) -> float:
    total_kb = 0
    for pid in pids:
        try:
            for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
                if line.startswith("Pss:"):
                    total_kb += int(line.split()[1])
                    break
        except OSError:
            pass
    return total_kb / 1024.0


def measure(followers: int, per_process: int, window_s: float, rate_hz: float, directory: Path) -> dict[str, Any]:
    data = benchlib.fleet_dict(
        [3, followers], rate_hz=rate_hz, fleet={"robots_per_process": per_process, "start_timeout_s": 150.0}
    )
    config_path = write_config(directory, data)
    config = load_config(config_path)
    labels = config.robot_labels()
    statuses: dict[str, Status] = {}
    mission: list[float] = []
    lock = threading.Lock()

    def on_status(sample: zenoh.Sample) -> None:
        try:
            status = decode(Status, sample.payload.to_bytes())
        except WireError:
            return
        with lock:
            statuses[str(sample.key_expr).split("/status/", 1)[1]] = status

    def on_mission(sample: zenoh.Sample) -> None:
        try:
            with lock:
                mission.append(decode(Mission, sample.payload.to_bytes()).t0)
        except WireError:
            pass

    row: dict[str, Any] = {
        "robots": len(labels),
        "robots_per_process": per_process,
        "rate_hz": rate_hz,
        "window_s": window_s,
    }
    started = time.time()
    with launched(config_path, log_dir=directory / f"logs-{len(labels)}-{per_process}") as launcher:
        with open_session(config.zenoh, wait_s=30.0) as session:
            session.declare_subscriber(f"fleet/{config.fleet.name}/status/**", on_status)
            session.declare_subscriber(f"fleet/{config.fleet.name}/mission", on_mission)
            deadline = time.monotonic() + 200.0
            while not mission and time.monotonic() < deadline and launcher.poll() is None:
                time.sleep(0.1)
            if not mission:
                row["error"] = "the fleet never set off"
                return row
            row["startup_s"] = round(mission[0] - started, 2)
            time.sleep(3.0)  # past the start's own hiccups
            pids = [pid for pid, _ in processes_mentioning(str(config_path))]
            row["processes"] = len(pids)
            with lock:
                before = {key: s.missed_periods for key, s in statuses.items()}
            cpu_before, wall_before = cpu_seconds(pids), time.monotonic()
            time.sleep(window_s)
            cpu_after, wall_after = cpu_seconds(pids), time.monotonic()
            row["pss_mb_total"] = round(pss_mb(pids), 1)
            with lock:
                after = {key: s.missed_periods for key, s in statuses.items()}
                states = [s.state for s in statuses.values()]
    benchlib.assert_gone(str(config_path))
    elapsed = wall_after - wall_before
    periods = elapsed * rate_hz
    missed = [after[key] - before[key] for key in after if key in before]
    row.update(
        robots_heard=len(missed),
        running=sum(1 for s in states if s == RobotState.RUNNING),
        missed_fraction_mean=round(sum(missed) / max(1, len(missed)) / periods, 5),
        missed_fraction_worst=round(max(missed, default=0) / periods, 5),
        cpu_cores=round((cpu_after - cpu_before) / elapsed, 3),
        cpu_percent_of_core_per_robot=round(100.0 * (cpu_after - cpu_before) / elapsed / len(labels), 2),
        pss_mb_per_robot=round(row["pss_mb_total"] / len(labels), 2),
    )
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument(
        "--cases",
        default="5x1,12x1,19x1,32x1,32x10,49x10",
        help="FOLLOWERSxROBOTS_PER_PROCESS,...: 4 + 3·FOLLOWERS robots each",
    )
    parser.add_argument("--window", type=float, default=15.0)
    parser.add_argument("--rate-hz", type=float, default=50.0)
    args = parser.parse_args()
    run = benchlib.Run("scale")
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-scale-") as tmp:
        for case in args.cases.split(","):
            followers, per_process = (int(x) for x in case.split("x"))
            rows.append(measure(followers, per_process, args.window, args.rate_hz, Path(tmp)))
            print(f"  {rows[-1]}", flush=True)
    carried = [
        r for r in rows if "error" not in r and r["missed_fraction_worst"] < 0.01 and r["running"] == r["robots"]
    ]
    best = {
        per: max((r["robots"] for r in carried if r["robots_per_process"] == per), default=0)
        for per in {r["robots_per_process"] for r in rows}
    }
    summary = "; ".join(
        f"{r['robots']} robots x{r['robots_per_process']}/proc: "
        + (
            r["error"]
            if "error" in r
            else f"missed worst {100 * r['missed_fraction_worst']:.2f} %, {r['cpu_cores']:.2f} cores, "
            f"{r['pss_mb_per_robot']:.1f} MB/robot, start-up {r['startup_s']:.1f} s"
        )
        for r in rows
    )
    run.finish({"cases": rows, "largest_under_1pct_missed": best}, summary)


if __name__ == "__main__":
    main()
