"""An agent's CPU beside the floor's, in one fleet: the agent / floor ratio taken at the same moment.

A fleet of 1 leader, 3 sub-leaders and 3 × F followers runs on one `fleet router`. Every third
follower is a `fleet agent` (sim bridge), the others are floor processes (bench/floor.py's worker: the
same client session, the same 50 Hz pacer, a 75 B pose and a 190 B reference a period, a token and a
status every 0.5 s): half of them with zenoh's threads as an agent has them
(`zenoh_session.ROBOT_RUNTIME`), the floor, and half with zenoh's defaults, the bare floor. All hear
the same parent through the same router under the same load. Over several windows of steady running
it measures each process's utime + stime and reports the followers' mean CPU, agents against each
floor, window by window: a ratio that holds on any machine and at any load, where figures measured
one after the other (scale.py's floor, then its case) move by a third between runs. It also splits
one process of each kind's CPU by thread (its Python loop, zenoh's receiving threads, zenoh's sending
thread, the rest) and counts the agents' missed periods.

A robot's reference goes out only while someone subscribes to it (`FleetLink.reference_heard`); the
followers here have no children, so an agent puts its pose alone where a floor process puts both.
`--watch-references` subscribes this benchmark's session to every reference, as a viewer would (a
ring channel never read: no Python per message), so that the agents put theirs as the floor does;
it writes `agent_cost_watched.json`.

    .venv/bin/python bench/agent_cost.py --followers 8 --windows 3 --window 10
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import benchlib
import zenoh
from fleet_harness import task_files, write_config
from floor import TICKS, cpu_seconds

from fleet.config import load_config
from fleet.contract.wire import RobotState, Status, WireError, decode
from fleet.runtime.zenoh_session import RUNTIME_ENV, open_session

KINDS = ("agent", "floor", "bare floor")
"""The followers compared, in turn: an agent, a floor process with the agents' zenoh threads, one
with zenoh's defaults."""
BARE_RUNTIME = "()"
"""$ZENOH_RUNTIME for zenoh's default thread pools (an empty RON struct)."""
SWITCH_FIELDS = ("voluntary_ctxt_switches:", "nonvoluntary_ctxt_switches:")
"""The fields of /proc/<pid>/task/<tid>/status that count a thread's context switches."""
THREAD_KINDS = {"python": ("python",), "zenoh rx": ("rx-", "app-"), "zenoh tx": ("tx-",), "other": ()}


def thread_seconds(pid: int) -> dict[str, float]:
    """CPU seconds of each thread of `pid` by kind: the Python loop, zenoh's receiving threads (rx, or
    app where rx is handed over to it), zenoh's sending thread (tx), the rest."""
    kinds = dict.fromkeys(THREAD_KINDS, 0.0)
    for comm, stat in task_files(pid, "comm", "stat"):
        name, fields = comm.strip(), stat.rsplit(")", 1)[1].split()
        kind = next((kind for kind, prefixes in THREAD_KINDS.items() if name.startswith(prefixes)), "other")
        kinds[kind] += (int(fields[11]) + int(fields[12])) / TICKS
    return kinds


def context_switches(pid: int) -> int:
    """Voluntary and involuntary context switches of every thread of `pid` so far: each is a wake (a
    timer, a lock handed over, the interpreter lock) and, among many processes, caches refilled."""
    return sum(
        int(line.split()[1])
        for (status,) in task_files(pid, "status")
        for line in status.splitlines()
        if line.startswith(SWITCH_FIELDS)
    )


def measure(
    followers: int, windows: int, window_s: float, rate_hz: float, directory: Path, watch_references: bool = False
) -> dict[str, Any]:
    config_path = write_config(directory, benchlib.fleet_dict([3, followers], rate_hz=rate_hz))
    config = load_config(config_path)
    statuses: dict[str, Status] = {}
    lock = threading.Lock()

    def on_status(sample: zenoh.Sample) -> None:
        try:
            status = decode(Status, sample.payload.to_bytes())
        except WireError:  # a floor process's status carries only a few of the fields
            return
        with lock:
            statuses[str(sample.key_expr).split("/status/", 1)[1]] = status

    kinds: dict[str, str] = {}  # label -> one of KINDS (the followers compared)
    processes: dict[str, subprocess.Popen[bytes]] = {}
    with benchlib.Router(config_path, directory / "router.log") as router:
        try:
            followers_seen = 0
            for robot in config.hierarchy.robots:
                label = str(robot.label)
                argv = benchlib.fleet_argv("agent", str(config_path), "--robot", label)
                env = dict(os.environ)
                if robot.label.level == 2:
                    kinds[label] = KINDS[followers_seen % len(KINDS)]
                    followers_seen += 1
                    if kinds[label] != "agent":
                        argv = [sys.executable, str(Path(__file__).with_name("floor.py")), "--worker"]
                        argv += [str(config_path), str(robot.number)]
                    if kinds[label] == "bare floor":
                        env[RUNTIME_ENV] = BARE_RUNTIME
                with (directory / f"{label.replace('/', '-')}.log").open("wb") as log:
                    processes[label] = subprocess.Popen(
                        argv, cwd=benchlib.REPO, env=env, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT
                    )
            agents = [label for label, kind in kinds.items() if kind == "agent"]
            with open_session(config.zenoh, wait_s=30.0) as session:
                session.declare_subscriber(f"fleet/{config.fleet.name}/status/**", on_status)
                if watch_references:
                    session.declare_subscriber(f"fleet/{config.fleet.name}/reference/**", zenoh.handlers.RingChannel(1))
                deadline = time.monotonic() + 120.0
                while time.monotonic() < deadline:
                    with lock:
                        running = sum(1 for a in agents if a in statuses and statuses[a].state == RobotState.RUNNING)
                    if running == len(agents) or any(p.poll() is not None for p in processes.values()):
                        break
                    time.sleep(0.2)
                exited = [label for label, p in processes.items() if p.poll() is not None]
                if running < len(agents) or exited:
                    why = f"{running} of {len(agents)} agents running"
                    return {"error": why + (f"; exited: {', '.join(exited[:5])}" if exited else "")}
                time.sleep(3.0)  # past the start's own hiccups (the sync's first rounds)
                one = {kind: processes[next(lab for lab, k in kinds.items() if k == kind)].pid for kind in KINDS}
                rows = []
                threads_before = {kind: thread_seconds(pid) for kind, pid in one.items()}
                switches_before = {kind: context_switches(pid) for kind, pid in one.items()}
                with lock:
                    missed_before = {a: statuses[a].missed_periods for a in agents}
                started = time.monotonic()
                for _ in range(windows):
                    before = {label: cpu_seconds([p.pid]) for label, p in processes.items()}
                    router_before, t0 = cpu_seconds([router.process.pid]), time.monotonic()
                    time.sleep(window_s)
                    after = {label: cpu_seconds([p.pid]) for label, p in processes.items()}
                    router_after, elapsed = cpu_seconds([router.process.pid]), time.monotonic() - t0
                    share = {label: 100.0 * (after[label] - before[label]) / elapsed for label in processes}
                    mean = {
                        kind: statistics.fmean(share[label] for label, k in kinds.items() if k == kind)
                        for kind in KINDS
                    }
                    rows.append(
                        {
                            "agent_percent_of_core": round(mean["agent"], 3),
                            "floor_percent_of_core": round(mean["floor"], 3),
                            "bare_floor_percent_of_core": round(mean["bare floor"], 3),
                            "agent_over_floor": round(mean["agent"] / mean["floor"], 3) if mean["floor"] else None,
                            "agent_over_bare_floor": (
                                round(mean["agent"] / mean["bare floor"], 3) if mean["bare floor"] else None
                            ),
                            "router_percent_of_core": round(100.0 * (router_after - router_before) / elapsed, 2),
                            "load_1min": benchlib.loadavg()[0],
                        }
                    )
                    print(f"  window {len(rows)}: {rows[-1]}", flush=True)
                total_s = time.monotonic() - started
                threads = {
                    kind: {
                        name: round(100.0 * (seconds - threads_before[kind][name]) / total_s, 3)
                        for name, seconds in thread_seconds(pid).items()
                    }
                    for kind, pid in one.items()
                }
                switches = {
                    kind: round((context_switches(pid) - switches_before[kind]) / (total_s * rate_hz), 2)
                    for kind, pid in one.items()
                }
                with lock:
                    missed = [statuses[a].missed_periods - missed_before[a] for a in agents]
        finally:
            for process in processes.values():
                if process.poll() is None:
                    process.send_signal(signal.SIGTERM)
            for process in processes.values():
                benchlib.stop_process(process)
    benchlib.assert_gone(str(config_path))
    periods = total_s * rate_hz

    def spread(name: str) -> dict[str, float]:
        ratios = [r[name] for r in rows if r[name] is not None]
        return {"mean": round(statistics.fmean(ratios), 3), "min": min(ratios), "max": max(ratios)}

    return {
        "robots": len(processes),
        "references_watched": watch_references,
        "agents_compared": len(agents),
        "floors_compared": sum(1 for kind in kinds.values() if kind == "floor"),
        "bare_floors_compared": sum(1 for kind in kinds.values() if kind == "bare floor"),
        "rate_hz": rate_hz,
        "window_s": window_s,
        "windows": rows,
        "agent_over_floor": spread("agent_over_floor"),
        "agent_over_bare_floor": spread("agent_over_bare_floor"),
        "percent_of_core_by_thread": threads,
        "context_switches_per_period": switches,
        "agents_missed_fraction_worst": round(max(missed, default=0) / periods, 5),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--followers", type=int, default=8, help="followers per sub-leader (a third of each kind)")
    parser.add_argument("--windows", type=int, default=3)
    parser.add_argument("--window", type=float, default=10.0, help="seconds per window")
    parser.add_argument("--rate-hz", type=float, default=50.0)
    parser.add_argument(
        "--watch-references", action="store_true", help="this benchmark subscribes to every reference, as a viewer"
    )
    args = parser.parse_args()
    run = benchlib.Run("agent_cost_watched" if args.watch_references else "agent_cost")
    with tempfile.TemporaryDirectory(prefix="bench-agent-cost-") as tmp:
        result = measure(args.followers, args.windows, args.window, args.rate_hz, Path(tmp), args.watch_references)
    if "error" in result:
        summary = result["error"]
    else:
        r, bare = result["agent_over_floor"], result["agent_over_bare_floor"]
        summary = (
            f"agent / floor side by side {r['mean']:.2f}x (windows {r['min']:.2f}-{r['max']:.2f}x), "
            f"/ bare floor {bare['mean']:.2f}x, {result['agents_compared']} agents beside "
            f"{result['floors_compared']} + {result['bare_floors_compared']} floor processes"
            + (", every reference watched" if args.watch_references else "")
        )
    run.finish(result, summary)


if __name__ == "__main__":
    main()
