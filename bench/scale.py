"""Scale: how many robots this machine carries at 50 Hz, with CPU, memory and start-up time.

Each case launches a fleet (`fleet launch`, sim bridges) of a tree of some shape (by default 1 leader,
3 sub-leaders and c followers each; deeper or wider trees by their group sizes, e.g. 1 + 3 + 9 + 90),
either one `fleet agent` process per robot (the real shape) or `fleet host` processes of several
robots each (`[fleet] robots_per_process`), and measures:
- start-up: from `fleet launch` being started to the leader's mission t0 (it sets off once
  every robot's liveliness token is seen);
- missed control periods over a window of steady running: the increase of each robot's
  Status.missed_periods over the window, divided by the periods in it (window × rate);
- each robot's step rate over the window: the increase of its Status.periods between its first
  and last status in the window over their time apart; the slowest robots are named;
- CPU: utime + stime of every process of the fleet (launcher, router, agents or hosts) over
  the window, as a share of one core, and per robot;
- memory: proportional set size (Pss, so shared pages are split) of those processes, per robot;
- the formation: the largest tracking error (distance to its virtual leader) any running robot's
  status reported over the window;
- the floor beside it (bench/floor.py, just before the case, as many bare-zenoh processes as the
  case starts, measured the same way): CPU per robot / floor CPU per process;
- start-up in detail: CPU seconds each process had spent when its liveliness token appeared,
  the machine's busy cores while the fleet started, and every token that went away (a session
  dropped, e.g. its lease expired); a case that never sets off says which robots never showed
  a token and whose sessions dropped.
"""

from __future__ import annotations

import argparse
import itertools
import math
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import benchlib
import floor
import zenoh
from fleet_harness import launched, processes_mentioning, robot_pids, write_config
from floor import cpu_seconds

from fleet.config import load_config
from fleet.contract.wire import Mission, RobotState, Status, WireError, decode
from fleet.ops.status import loop_rate_hz
from fleet.runtime.zenoh_session import open_session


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


class Tokens:
    """Every robot's liveliness token as the benchmark hears it: when each first appeared, the CPU
    seconds its process had spent by then, and every token that went away (a session dropped)."""

    def __init__(self, config_path: Path) -> None:
        self.config_path = config_path
        self.lock = threading.Lock()
        self.first_s: dict[str, float] = {}
        self.cpu_s: dict[str, float] = {}
        self.dropped: list[tuple[float, str]] = []
        self.pids: dict[str, int] = {}

    def on_alive(self, sample: zenoh.Sample) -> None:
        who = str(sample.key_expr).split("/alive/", 1)[1]
        now = time.monotonic()
        with self.lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                self.dropped.append((now, who))
                return
            if who in self.first_s:
                return
            self.first_s[who] = now
            pid = self.pids.get(who)
        if pid is None:
            found = robot_pids(self.config_path)
            with self.lock:
                self.pids.update(found)
            pid = found.get(who)
        if pid is not None:
            cpu = cpu_seconds([pid])
            with self.lock:
                self.cpu_s[who] = cpu

    def drop_bursts(self, since: float, gap_s: float = 0.5) -> list[list[float]]:
        """Drops grouped in bursts (a gap of `gap_s` ends one): [seconds after `since`, tokens].
        Most of the fleet at one instant is the observer's or the router's session, not theirs."""
        with self.lock:
            times = sorted(at for at, _ in self.dropped)
        bursts: list[list[float]] = []
        last = -1e9
        for at in times:
            if at - last > gap_s:
                bursts.append([round(at - since, 1), 0])
            bursts[-1][1] += 1
            last = at
        return bursts

    def drops_since(self, since: float) -> list[str]:
        with self.lock:
            return sorted({who for at, who in self.dropped if at >= since})


def parse_case(case: str) -> tuple[list[int], int]:
    """`FOLLOWERSxPER_PROCESS` (a leader, 3 sub-leaders, FOLLOWERS each) or `1+N1+N2+...xPER_PROCESS` (the
    robots of each level: 1+3+9+90 is groups of 3, 3 and 10; 1+99 is one level of 99): the group size of
    each level, and the robots a process."""
    shape, _, per = case.partition("x")
    if "+" not in shape:
        return [3, int(shape)], int(per)
    counts = [int(c) for c in shape.split("+")]
    if counts[0] != 1 or any(below % above for above, below in itertools.pairwise(counts)):
        raise SystemExit(f"--cases {case}: 1+N1+N2+..., each level a multiple of the one above")
    return [below // above for above, below in itertools.pairwise(counts)], int(per)


def _shape(children: list[int]) -> str:
    """The robots of each level, 1+3+96."""
    counts, width = [1], 1
    for count in children:
        width *= count
        counts.append(width)
    return "+".join(map(str, counts))


def measure(
    children: list[int],
    per_process: int,
    window_s: float,
    rate_hz: float,
    directory: Path,
    start_wait_s: float,
    log_root: Path | None = None,
) -> dict[str, Any]:
    data = benchlib.fleet_dict(
        children,
        rate_hz=rate_hz,
        fleet={"robots_per_process": per_process, "start_timeout_s": max(10.0, start_wait_s - 20.0)},
    )
    config_path = write_config(directory, data)
    config = load_config(config_path)
    labels = config.robot_labels()
    statuses: dict[str, Status] = {}
    mission: list[float] = []
    lock = threading.Lock()
    tokens = Tokens(config_path)

    worst_error_m: dict[str, float] = {}  # over the window, each running robot's largest tracking error
    windows: dict[str, tuple[Status, Status]] = {}  # each robot's first and last status in the window
    measuring = threading.Event()

    def on_status(sample: zenoh.Sample) -> None:
        try:
            status = decode(Status, sample.payload.to_bytes())
        except WireError:
            return
        who = str(sample.key_expr).split("/status/", 1)[1]
        with lock:
            statuses[who] = status
            if measuring.is_set() and status.state == RobotState.RUNNING:
                worst_error_m[who] = max(worst_error_m.get(who, 0.0), status.tracking_error_m)
            if measuring.is_set():
                windows[who] = (windows.get(who, (status,))[0], status)

    def on_mission(sample: zenoh.Sample) -> None:
        try:
            with lock:
                mission.append(decode(Mission, sample.payload.to_bytes()).t0)
        except WireError:
            pass

    row: dict[str, Any] = {
        "robots": len(labels),
        "shape": _shape(children),
        "robots_per_process": per_process,
        "rate_hz": rate_hz,
        "window_s": window_s,
        "lease_ms": config.zenoh.lease_ms,
    }
    started, started_mono, busy_before = time.time(), time.monotonic(), floor.machine_busy_s()
    log_dir = (log_root or directory) / f"logs-{len(labels)}-{per_process}"
    with launched(config_path, log_dir=log_dir) as launcher:
        with open_session(config.zenoh, wait_s=30.0) as session:
            session.declare_subscriber(f"fleet/{config.fleet.name}/status/**", on_status)
            session.declare_subscriber(f"fleet/{config.fleet.name}/mission", on_mission)
            session.liveliness().declare_subscriber(
                f"fleet/{config.fleet.name}/alive/**", tokens.on_alive, history=True
            )
            deadline = time.monotonic() + start_wait_s
            observer_lost: list[float] = []  # when this benchmark's own session had no router
            while not mission and time.monotonic() < deadline and launcher.poll() is None:
                time.sleep(0.1)
                if not list(session.info.routers_zid()):
                    observer_lost.append(round(time.monotonic() - started_mono, 1))
                with tokens.lock:
                    unknown = len(tokens.pids) < len(labels)
                if unknown:
                    found = robot_pids(config_path)
                    with tokens.lock:
                        tokens.pids.update(found)
            up_s = time.monotonic() - started_mono
            row["startup_machine_cores"] = round((floor.machine_busy_s() - busy_before) / up_s, 2)
            with tokens.lock:
                seen, token_cpu = dict(tokens.first_s), sorted(tokens.cpu_s.values())
            row["startup_cpu_s_per_process"] = benchlib.percentiles(token_cpu)
            row["tokens_seen"] = len(seen)
            row["dropped_during_start"] = tokens.drops_since(0.0)
            with tokens.lock:
                row["drop_events_during_start"] = len(tokens.dropped)
            row["drop_bursts_during_start"] = tokens.drop_bursts(started_mono)
            row["observer_lost_router_s"] = observer_lost
            row["load_1min_after_start"] = benchlib.loadavg()[0]
            if seen:
                row["all_tokens_s"] = round(max(seen.values()) - started_mono, 2) if len(seen) == len(labels) else None
            if not mission:
                missing = [str(label) for label in labels if str(label) not in seen]
                why = [f"the fleet never set off in {start_wait_s:.0f} s"]
                if launcher.poll() is not None:
                    why.append(f"fleet launch exited with {launcher.returncode}")
                if missing:
                    why.append(f"{len(missing)} robots never showed a token ({', '.join(missing[:8])})")
                if row["dropped_during_start"]:
                    dropped = row["dropped_during_start"]
                    why.append(f"{len(dropped)} robots' sessions dropped ({', '.join(dropped[:8])})")
                row["error"] = "; ".join(why)
                return row
            row["startup_s"] = round(mission[0] - started, 2)
            time.sleep(3.0)  # past the start's own hiccups
            pids = [pid for pid, _ in processes_mentioning(str(config_path))]
            row["processes"] = len(pids)
            with lock:
                before = {key: s.missed_periods for key, s in statuses.items()}
            cpu_before, wall_before = cpu_seconds(pids), time.monotonic()
            measuring.set()
            time.sleep(window_s)
            measuring.clear()
            cpu_after, wall_after = cpu_seconds(pids), time.monotonic()
            with lock:  # before Pss: reading a process's smaps stalls it
                after = {key: s.missed_periods for key, s in statuses.items()}
                states = [s.state for s in statuses.values()]
                rates = {key: loop_rate_hz(*pair) for key, pair in windows.items()}
            row["pss_mb_total"] = round(pss_mb(pids), 1)
            row["dropped_during_window"] = tokens.drops_since(wall_before)
    benchlib.assert_gone(str(config_path))
    elapsed = wall_after - wall_before
    periods = elapsed * rate_hz
    missed_by = {key: after[key] - before[key] for key in after if key in before}
    missed = list(missed_by.values())
    worst = sorted(missed_by.items(), key=lambda item: -item[1])[:3]
    slowest = sorted((rate, key) for key, rate in rates.items() if rate is not None)[:3]
    row.update(
        robots_heard=len(missed),
        running=sum(1 for s in states if s == RobotState.RUNNING),
        missed_fraction_mean=round(sum(missed) / max(1, len(missed)) / periods, 5),
        missed_fraction_worst=round(max(missed, default=0) / periods, 5),
        missed_worst_robots={key: round(count / periods, 5) for key, count in worst if count},
        rate_hz_slowest=round(slowest[0][0], 2) if slowest else None,
        rate_hz_slowest_robots={key: round(rate, 2) for rate, key in slowest},
        cpu_cores=round((cpu_after - cpu_before) / elapsed, 3),
        cpu_percent_of_core_per_robot=round(100.0 * (cpu_after - cpu_before) / elapsed / len(labels), 2),
        pss_mb_per_robot=round(row["pss_mb_total"] / len(labels), 2),
        tracking_error_worst_m=round(max(worst_error_m.values(), default=0.0), 4),
        tracking_error_robots=len(worst_error_m),
    )
    return row


def with_floor(row: dict[str, Any], floor_row: dict[str, Any]) -> dict[str, Any]:
    """The case's CPU per robot as a ratio to the floor's CPU per process measured beside it."""
    row["floor"] = {k: floor_row.get(k) for k in ("processes", "cpu_percent_of_core_per_process", "cpu_cores", "error")}
    per_process = floor_row.get("cpu_percent_of_core_per_process")
    if "cpu_percent_of_core_per_robot" in row and per_process:
        row["cpu_per_robot_over_floor"] = round(row["cpu_percent_of_core_per_robot"] / per_process, 2)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument(
        "--cases",
        default="5x1,12x1,32x1,1+3+9+90x1,1+99x1,32x10,166x126,332x250",
        help="FOLLOWERSxROBOTS_PER_PROCESS,...: 4 + 3·FOLLOWERS robots each (32x1: 100 agent processes; "
        "or a tree by its robots per level, 1+3+9+90x1 four levels deep, 1+99x1 one level wide; "
        "166x126: 502 robots in 4 hosts; 332x250: 1000 robots in 4 hosts; any shape, e.g. 166x50 for 11 hosts). "
        "Hosts: on 2 cores a few large ones carry most (each loop on one core, under a GIL: 2 hosts of 251 "
        "and 4 of 126 both carry 502 robots, 4 of 250 come closest for 1000, 2 of 500 do not fit a period)",
    )
    parser.add_argument("--window", type=float, default=15.0)
    parser.add_argument("--rate-hz", type=float, default=50.0)
    parser.add_argument("--start-wait", type=float, default=120.0, help="seconds a case may take to set off")
    parser.add_argument("--log-dir", type=Path, default=None, help="keep every process's log here")
    parser.add_argument("--no-floor", action="store_true", help="skip the floor beside each case (no ratios)")
    parser.add_argument(
        "--name", default="scale", help="results name: bench/results/NAME.json (scale-shapes: the trees by shape)"
    )
    args = parser.parse_args()
    run = benchlib.Run(args.name)
    rows = []
    floors: dict[int, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory(prefix="bench-scale-") as tmp:
        for case in args.cases.split(","):
            children, per_process = parse_case(case)
            robots = benchlib.robots_of(children)
            # The floor beside the case, with as many processes as the case starts (one per robot,
            # or one per host), measured the same way, just before it; once per size in a run.
            processes = math.ceil(robots / per_process)
            if not args.no_floor and processes not in floors:
                benchlib.wait_until_quiet()
                floors[processes] = floor.floor_cpu(processes, args.window, args.rate_hz)
                print(f"  floor {floors[processes]}", flush=True)
            quiet = benchlib.wait_until_quiet()  # not on the tail of the case before (100 processes ending)
            row = measure(children, per_process, args.window, args.rate_hz, Path(tmp), args.start_wait, args.log_dir)
            row.update(quiet)
            if processes in floors:
                row = with_floor(row, floors[processes])
            rows.append(row)
            print(f"  {rows[-1]}", flush=True)
    carried = [  # every robot running, none missing 1 % of its periods, and none stepping below 99 % of the rate
        r
        for r in rows
        if "error" not in r
        and r["missed_fraction_worst"] < 0.01
        and r["running"] == r["robots"]
        and (r["rate_hz_slowest"] or 0.0) >= 0.99 * r["rate_hz"]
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
            else f"missed worst {100 * r['missed_fraction_worst']:.2f} %, slowest {r['rate_hz_slowest']} Hz, "
            f"{r['cpu_cores']:.2f} cores, "
            f"{r['pss_mb_per_robot']:.1f} MB/robot, start-up {r['startup_s']:.1f} s"
            + (f", {r['cpu_per_robot_over_floor']:.2f}x floor" if "cpu_per_robot_over_floor" in r else "")
        )
        for r in rows
    )
    run.finish({"cases": rows, "floors": list(floors.values()), "largest_carried": best}, summary)


if __name__ == "__main__":
    main()
