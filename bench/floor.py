"""The bare-zenoh floor: what a robot process costs with nothing but zenoh-python and msgpack.

A floor process is issue 13's minimal robot: a zenoh client of one router (its session opened by
`fleet.runtime.zenoh_session.open_session`, so the transport settings and the lease are the
agents'), which every period at 50 Hz reads its parent's reference from a ring channel, publishes
a 75 B pose and a 190 B reference (msgpack, the wire's field names), holds a liveliness token and,
every 0.5 s as an agent does, a status with its missed periods. N of them in the fleet's tree (the
leader has no parent) with their router give the floor CPU per process (`floor_cpu`); a put
through the router to a callback in another process gives the floor hop latency
(`floor_latency`). scale.py and latency.py call both in the same run as their own figures and
report each figure as a ratio to them, so the table reads on any machine.

    .venv/bin/python bench/floor.py --processes 10 --window 10
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import benchlib
import msgpack

TICKS = os.sysconf("SC_CLK_TCK")
STATUS_PERIOD_S = 0.5  # as fleet/runtime/link.py
FOLLOWER_GROUPS = 3  # the scale bench's shape: a leader, 3 sub-leaders, followers under each


# ----- /proc ----------------------------------------------------------------------------------------
def cpu_seconds(pids: list[int]) -> float:
    """utime + stime of `pids` (processes already gone count nothing)."""
    total = 0
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            total += int(fields[11]) + int(fields[12])
        except (OSError, IndexError):
            pass
    return total / TICKS


def machine_busy_s() -> float:
    """CPU seconds the whole machine has spent not idle since boot (all cores, from /proc/stat)."""
    fields = benchlib.machine_jiffies()
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)
    return (sum(fields[:8]) - idle) / TICKS


# ----- one floor process ----------------------------------------------------------------------------
def worker(config_path: str, number: int) -> None:
    """One floor process: robot `number` of the config, until SIGTERM."""
    import zenoh

    from fleet.config import load_config
    from fleet.contract.keys import Keys
    from fleet.contract.wire import Pose, Reference, Status
    from fleet.runtime.pacing import Pacer
    from fleet.runtime.zenoh_session import open_session, use_robot_runtime

    use_robot_runtime()  # zenoh's threads as an agent has them
    config = load_config(config_path)
    hierarchy = config.hierarchy
    label, parent = hierarchy.robots[number].label, hierarchy.parent(number)
    keys = Keys(config.fleet.name)
    # The wire's field names, taken from its models once; per period only numbers change.
    pose = Pose(t=time.time(), x=0.0, y=0.0, theta=0.0, v=0.0, omega=0.0).model_dump()
    reference = Reference(t=time.time(), x=0.0, y=0.0, vx=0.0, vy=0.0, ax=0.0, ay=0.0, theta=0.0, v=0.0, omega=0.0)
    ref = reference.model_dump()
    status = Status(t=time.time(), state="running").model_dump()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    drop = zenoh.CongestionControl.DROP
    with open_session(config.zenoh, wait_s=60.0) as session:
        pose_pub = session.declare_publisher(keys.pose(label), congestion_control=drop, express=True)
        ref_pub = session.declare_publisher(keys.reference(label), congestion_control=drop, express=True)
        status_pub = session.declare_publisher(keys.status(label), congestion_control=drop)
        sub = None
        if parent is not None:
            sub = session.declare_subscriber(keys.reference(parent.label), zenoh.handlers.RingChannel(4))
        token = session.liveliness().declare_token(keys.alive(label))
        missed_total, received, next_status = 0, 0, 0.0
        x = y = 0.0
        for missed in Pacer(config.period_s).periods(stop):
            missed_total += missed
            now = time.time()
            if sub is not None:
                newest = None
                while (sample := sub.try_recv()) is not None:
                    newest = sample
                if newest is not None:
                    parent_ref = msgpack.unpackb(newest.payload.to_bytes(), raw=False)
                    x, y = parent_ref["x"] - 2.0, parent_ref["y"]
                    received += 1
            else:
                x += 0.02
            pose.update(t=now, x=x, y=y, theta=0.1, v=1.0, omega=0.01)
            pose_pub.put(msgpack.packb(pose, use_bin_type=True))
            ref.update(t=now, x=x, y=y, vx=1.0, vy=0.0, theta=0.1, v=1.0, omega=0.01)
            ref_pub.put(msgpack.packb(ref, use_bin_type=True))
            if now >= next_status:
                status.update(t=now, missed_periods=missed_total, detail=f"received {received}")
                status_pub.put(msgpack.packb(status, use_bin_type=True))
                next_status = now + STATUS_PERIOD_S
        token.undeclare()


# ----- N of them --------------------------------------------------------------------------------------
def shape_for(processes: int) -> list[int]:
    """Group sizes of a fleet holding at least `processes` robots in the scale bench's shape."""
    if processes <= 1 + FOLLOWER_GROUPS:
        return [max(1, processes - 1)]
    return [FOLLOWER_GROUPS, math.ceil((processes - 1 - FOLLOWER_GROUPS) / FOLLOWER_GROUPS)]


def floor_config(directory: Path, processes: int, rate_hz: float, lease_ms: int | None) -> Path:
    from fleet_harness import write_config

    zenoh_table = {} if lease_ms is None else {"lease_ms": lease_ms}
    data = benchlib.fleet_dict(shape_for(processes), rate_hz=rate_hz, zenoh=zenoh_table)
    return write_config(directory, data)


def floor_cpu(
    n: int,
    window_s: float = 10.0,
    rate_hz: float = 50.0,
    lease_ms: int | None = None,
    settle_s: float = 3.0,
    start_timeout_s: float = 120.0,
) -> dict[str, Any]:
    """N floor processes and their `fleet router`: CPU per process over `window_s` of steady
    running (utime + stime from /proc, as scale.py measures a fleet), missed periods, start-up
    (until every token is seen; CPU seconds each process spent until its token appeared), the
    machine's CPU while they start, and tokens lost during the window."""
    import zenoh

    from fleet.config import load_config
    from fleet.runtime.zenoh_session import open_session

    with tempfile.TemporaryDirectory(prefix="bench-floor-") as tmp:
        directory = Path(tmp)
        config_path = floor_config(directory, n, rate_hz, lease_ms)
        config = load_config(config_path)
        labels = [str(label) for label in config.robot_labels()[:n]]
        row: dict[str, Any] = {
            "processes": n,
            "rate_hz": rate_hz,
            "window_s": window_s,
            "lease_ms": config.zenoh.lease_ms,
        }
        lock = threading.Lock()
        missed: dict[str, int] = {}
        token_cpu_s: dict[str, float] = {}
        token_at: dict[str, float] = {}
        drops: list[str] = []
        pids: dict[str, int] = {}

        def on_status(sample: zenoh.Sample) -> None:
            data = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
            with lock:
                missed[str(sample.key_expr).split("/status/", 1)[1]] = int(data["missed_periods"])

        def on_alive(sample: zenoh.Sample) -> None:
            who = str(sample.key_expr).split("/alive/", 1)[1]
            with lock:
                if sample.kind == zenoh.SampleKind.DELETE:
                    drops.append(who)
                elif who not in token_at and who in pids:
                    token_at[who] = time.monotonic()
                    token_cpu_s[who] = cpu_seconds([pids[who]])

        workers: list[subprocess.Popen[bytes]] = []
        with benchlib.Router(config_path, directory / "router.log") as router:
            try:
                with open_session(config.zenoh, wait_s=10.0) as session:
                    session.declare_subscriber(f"fleet/{config.fleet.name}/status/**", on_status)
                    session.liveliness().declare_subscriber(f"fleet/{config.fleet.name}/alive/**", on_alive)
                    busy_before, started = machine_busy_s(), time.monotonic()
                    for number, label in enumerate(labels):
                        log = (directory / f"floor-{number}.log").open("wb")
                        process = subprocess.Popen(
                            [sys.executable, __file__, "--worker", str(config_path), str(number)],
                            cwd=benchlib.REPO,
                            stdin=subprocess.DEVNULL,
                            stdout=log,
                            stderr=subprocess.STDOUT,
                        )
                        log.close()
                        with lock:
                            pids[label] = process.pid
                        workers.append(process)
                    deadline = started + start_timeout_s
                    while time.monotonic() < deadline:
                        with lock:
                            if len(token_at) == n:
                                break
                        if all(process.poll() is not None for process in workers):
                            break
                        time.sleep(0.05)
                    up_s = time.monotonic() - started
                    busy_s = machine_busy_s() - busy_before
                    with lock:
                        missing = [label for label in labels if label not in token_at]
                        startup = sorted(token_cpu_s.values())
                        dropped_at_start = sorted(set(drops))
                    row["startup_machine_cores"] = round(busy_s / up_s, 2)
                    row["startup_cpu_s_per_process"] = benchlib.percentiles(startup)
                    row["dropped_during_start"] = dropped_at_start
                    if missing:
                        row["error"] = f"{len(missing)} of {n} never showed a token: {', '.join(missing[:10])}"
                        exited = [(number, p.returncode) for number, p in enumerate(workers) if p.poll() is not None]
                        if exited:
                            tail = (directory / f"floor-{exited[0][0]}.log").read_text()[-300:]
                            row["error"] += f"; {len(exited)} exited (first: {exited[0][1]}, {tail!r})"
                        return row
                    row["startup_s"] = round(max(token_at.values()) - started, 2)
                    time.sleep(settle_s)
                    measured = [router.process.pid, *(p.pid for p in workers)]
                    with lock:
                        before, drops_before = dict(missed), len(drops)
                    cpu_before, router_before, wall_before = (
                        cpu_seconds(measured),
                        cpu_seconds([router.process.pid]),
                        time.monotonic(),
                    )
                    time.sleep(window_s)
                    cpu_after, router_after, wall_after = (
                        cpu_seconds(measured),
                        cpu_seconds([router.process.pid]),
                        time.monotonic(),
                    )
                    with lock:
                        after, dropped = dict(missed), sorted(set(drops[drops_before:]))
            finally:
                for process in workers:
                    if process.poll() is None:
                        process.send_signal(signal.SIGTERM)
                for process in workers:
                    benchlib.stop_process(process)
        benchlib.assert_gone(str(config_path))
    elapsed = wall_after - wall_before
    periods = elapsed * rate_hz
    lost = [after[k] - before[k] for k in after if k in before]
    cores = (cpu_after - cpu_before) / elapsed
    row.update(
        heard=len(lost),
        dropped_during_window=dropped,
        missed_fraction_mean=round(sum(lost) / max(1, len(lost)) / periods, 5),
        missed_fraction_worst=round(max(lost, default=0) / periods, 5),
        cpu_cores=round(cores, 3),
        router_cores=round((router_after - router_before) / elapsed, 3),
        cpu_percent_of_core_per_process=round(100.0 * cores / n, 3),
    )
    return row


# ----- one hop ------------------------------------------------------------------------------------------
def latency_child(config_path: str, count: int) -> None:
    """Subscribe with a callback, stamp each arrival, print the delays (arrival - `t`) as JSON."""
    from fleet.config import load_config
    from fleet.runtime.zenoh_session import open_session

    config = load_config(config_path)
    delays: list[float] = []
    done = threading.Event()

    last_arrival = [0.0]

    def on_sample(sample: Any) -> None:
        arrived = last_arrival[0] = time.time()
        delays.append(arrived - msgpack.unpackb(sample.payload.to_bytes(), raw=False)["t"])
        if len(delays) >= count:
            done.set()

    with open_session(config.zenoh) as session:
        session.declare_subscriber(f"fleet/{config.fleet.name}/reference/1/0/1", on_sample)
        print("ready", flush=True)
        deadline = time.monotonic() + count / 10.0 + 60.0
        while not done.wait(0.5) and time.monotonic() < deadline:
            if delays and time.time() - last_arrival[0] > 2.0:
                break  # the sender is done; some were lost
    print(json.dumps(delays), flush=True)


def floor_latency(duration_s: float = 20.0, rate_hz: float = 50.0, warmup: int = 50) -> dict[str, Any]:
    """The bare subscriber's latency: a 190 B reference put (DROP, express, as an agent puts it)
    by this process at `rate_hz` through a `fleet router` to a callback in another process, from
    `time.time()` before the put to `time.time()` first thing in the callback: one hop."""
    import zenoh

    from fleet.config import load_config
    from fleet.contract.wire import Reference
    from fleet.runtime.zenoh_session import open_session

    count = int(duration_s * rate_hz)
    ref = Reference(
        t=time.time(), x=0.0, y=0.0, vx=0.0, vy=0.0, ax=0.0, ay=0.0, theta=0.0, v=0.0, omega=0.0
    ).model_dump()
    with tempfile.TemporaryDirectory(prefix="bench-floor-latency-") as tmp:
        config_path = floor_config(Path(tmp), 2, rate_hz, None)
        config = load_config(config_path)
        with benchlib.Router(config_path, Path(tmp) / "router.log"):
            with open_session(config.zenoh) as session:
                publisher = session.declare_publisher(
                    f"fleet/{config.fleet.name}/reference/1/0/1",
                    congestion_control=zenoh.CongestionControl.DROP,
                    express=True,
                )
                child = subprocess.Popen(
                    [sys.executable, __file__, "--latency-child", str(config_path), str(count + warmup)],
                    cwd=benchlib.REPO,
                    stdout=subprocess.PIPE,
                    text=True,
                )
                try:
                    assert child.stdout is not None
                    if child.stdout.readline().strip() != "ready":
                        raise RuntimeError("the floor latency receiver did not start")
                    time.sleep(1.0)  # let the subscription reach the router
                    period_s, next_put = 1.0 / rate_hz, time.monotonic()
                    for _ in range(count + warmup):
                        ref.update(t=time.time())
                        publisher.put(msgpack.packb(ref, use_bin_type=True))
                        next_put += period_s
                        time.sleep(max(0.0, next_put - time.monotonic()))
                    out, _ = child.communicate(timeout=90.0)
                finally:
                    benchlib.stop_process(child)
        benchlib.assert_gone(str(config_path))
    delays = json.loads(out.strip().splitlines()[-1])[warmup:]
    return {
        "rate_hz": rate_hz,
        "payload_bytes": len(msgpack.packb(ref, use_bin_type=True)),
        "sent": count,
        "lost": count - len(delays),
        "hop_ms": benchlib.percentiles(delays, 1e3),
    }


def main() -> None:
    if len(sys.argv) == 4 and sys.argv[1] == "--worker":
        worker(sys.argv[2], int(sys.argv[3]))
        return
    if len(sys.argv) == 4 and sys.argv[1] == "--latency-child":
        latency_child(sys.argv[2], int(sys.argv[3]))
        return
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--processes", default="10", help="N,N,...: floor processes per case")
    parser.add_argument("--window", type=float, default=10.0, help="seconds of CPU measured")
    parser.add_argument("--rate-hz", type=float, default=50.0)
    parser.add_argument("--lease-ms", type=int, default=None, help="default: the config's (1000)")
    parser.add_argument("--latency-s", type=float, default=10.0, help="seconds of hop latency (0: none)")
    args = parser.parse_args()
    run = benchlib.Run("floor")
    cases = []
    for n in (int(x) for x in args.processes.split(",")):
        cases.append(floor_cpu(n, args.window, args.rate_hz, args.lease_ms))
        print(f"  {cases[-1]}", flush=True)
    results: dict[str, Any] = {"cpu": cases}
    if args.latency_s > 0:
        results["latency"] = floor_latency(args.latency_s, args.rate_hz)
    parts = [
        f"{c['processes']} processes: "
        + (
            c["error"]
            if "error" in c
            else f"{c['cpu_percent_of_core_per_process']:.2f} %/process ({c['cpu_cores']:.2f} cores with the router), "
            f"missed worst {100 * c['missed_fraction_worst']:.2f} %"
        )
        for c in cases
    ]
    if "latency" in results:
        hop = results["latency"]["hop_ms"]
        parts.append(f"hop p50/p99 {hop['p50']:.2f}/{hop['p99']:.2f} ms")
    run.finish(results, "; ".join(parts))


if __name__ == "__main__":
    main()
