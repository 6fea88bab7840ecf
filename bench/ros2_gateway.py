"""The ROS 2 gateway's CPU per robot: `fleet ros2` republishing 9 and 100 robots at 10 and 50 Hz.

A feeder process (this script with `--feed`) stands for the fleet: on one `fleet router` it puts
every robot's pose and reference at the fleet's 50 Hz and its status at 2 Hz, on the fleet's keys,
as agents do. The gateway (`fleet ros2 CONFIG`, `[ros2] rate_hz` 10 or 50) converts them and puts
each robot's PoseStamped, Odometry and reference, /tf and /diagnostics on rmw_zenoh's keys; this
process holds a subscription to every key of the ROS 2 domain (a ring channel never read: the
samples flow, no Python here per sample), as a ROS 2 machine listening to everything would. Over
one window of steady running it takes the gateway's utime + stime, its messages published (from
its own /diagnostics), and reports CPU per robot. Figures move with the machine's load: the JSON
holds /proc/loadavg at start and end.

    nice -n 10 .venv/bin/python bench/ros2_gateway.py --window 8
"""

from __future__ import annotations

import argparse
import math
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import benchlib
import zenoh
from fleet_harness import write_config
from floor import cpu_seconds

from fleet.config import load_config
from fleet.contract.keys import Keys
from fleet.contract.wire import Pose, Reference, Status, encode, encode_batch, encode_fields
from fleet.runtime.zenoh_session import open_session

CASES = ((9, 10.0), (9, 50.0), (100, 10.0), (100, 50.0))
SHAPES = {9: [2, 3], 100: [3, 32]}
"""Group sizes of a leader, sub-leaders and followers: 1 + 2 + 6 and 1 + 3 + 96 robots."""
FLEET_RATE_HZ = 50.0


def feed(config_path: str) -> None:
    """The fleet's wire for every robot of the config as its agents put it for a watcher: a batch of its
    pose and reference at 50 Hz (`watch_batch.py`), statuses at 2 Hz."""
    config = load_config(config_path)
    keys, labels = Keys(config.fleet.name), config.robot_labels()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with open_session(config.zenoh) as session:
        batch_pubs = [session.declare_publisher(keys.batch(label)) for label in labels]  # one robot a process
        status_pubs = [session.declare_publisher(keys.status(label)) for label in labels]
        period, step, started = 1.0 / FLEET_RATE_HZ, 0, time.monotonic()
        while not stop.is_set():
            now = time.time()
            for n, (label, batch_pub) in enumerate(zip(labels, batch_pubs, strict=True)):
                angle = math.remainder(0.03 * step * period + 0.1 * n, math.tau)
                x, y, theta = 30.0 * math.cos(angle), 30.0 * math.sin(angle), angle + math.pi / 2
                pose = encode_fields(Pose, (now, x, y, theta, 0.9, 0.03))
                reference = encode_fields(Reference, (now, x, y, 0.1, 0.2, 0.0, 0.0, theta, 0.9, 0.03, 0.0, 0.0, 0.0))
                batch_pub.put(encode_batch(now, {label.key(): pose}, {label.key(): reference}))
            if step % int(FLEET_RATE_HZ / 2) == 0:
                for status_pub in status_pubs:
                    status_pub.put(encode(Status(t=now, state="running", periods=step)))
            step += 1
            stop.wait(max(0.0, started + step * period - time.monotonic()))


def published(diagnostics: list[bytes]) -> int:
    """Messages the gateway says it published, from its newest /diagnostics (rosbags parses it)."""
    from rosbags.typesys import Stores, get_typestore

    if not diagnostics:
        return -1
    store = get_typestore(Stores.ROS2_JAZZY)
    array = store.deserialize_cdr(diagnostics[-1], "diagnostic_msgs/msg/DiagnosticArray")
    own = next(s for s in array.status if s.name.endswith("/fleet_gateway"))
    return int({kv.key: kv.value for kv in own.values}["messages published"])


def measure(robots: int, rate_hz: float, window_s: float, directory: Path) -> dict[str, Any]:
    data = benchlib.fleet_dict(SHAPES[robots], rate_hz=FLEET_RATE_HZ, ros2={"enabled": True, "rate_hz": rate_hz})
    config_path = write_config(directory, data)
    config = load_config(config_path)
    assert len(config.robot_labels()) == robots
    logs = directory / f"{robots}-{rate_hz:g}"
    logs.mkdir()
    with benchlib.Router(config_path, logs / "router.log"), open_session(config.zenoh) as session:
        ring = session.declare_subscriber(f"{config.ros2.domain_id}/**", zenoh.handlers.RingChannel(1))
        diagnostics: list[bytes] = []
        diag_sub = session.declare_subscriber(
            f"{config.ros2.domain_id}/diagnostics/**", lambda s: diagnostics.append(s.payload.to_bytes())
        )
        children = []
        try:
            for name, argv in (
                ("feeder", [sys.executable, __file__, "--feed", str(config_path)]),
                ("gateway", benchlib.fleet_argv("ros2", str(config_path))),
            ):
                with (logs / f"{name}.log").open("wb") as out:
                    children.append(subprocess.Popen(argv, cwd=benchlib.REPO, stdout=out, stderr=subprocess.STDOUT))
            gateway = children[1]
            time.sleep(4.0)  # start-up and the first conversions
            if any(child.poll() is not None for child in children):
                raise RuntimeError(f"a child exited early: see {logs}")
            before_cpu, before_msgs, started = (
                cpu_seconds([gateway.pid]),
                published(diagnostics),
                time.monotonic(),
            )
            time.sleep(window_s)
            after_cpu, after_msgs = cpu_seconds([gateway.pid]), published(diagnostics)
            elapsed = time.monotonic() - started
            if after_msgs <= before_msgs:
                raise RuntimeError(f"the gateway published nothing in the window: see {logs}")
        finally:
            for child in reversed(children):
                benchlib.stop_process(child)
            ring.undeclare()
            diag_sub.undeclare()
    cpu_percent = 100.0 * (after_cpu - before_cpu) / elapsed
    return {
        "robots": robots,
        "rate_hz": rate_hz,
        "window_s": round(elapsed, 2),
        "gateway_cpu_percent": round(cpu_percent, 2),
        "cpu_percent_per_robot": round(cpu_percent / robots, 3),
        "messages_per_s": round((after_msgs - before_msgs) / elapsed, 1),
        "messages_expected_per_s": robots * 3 * rate_hz + rate_hz,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--window", type=float, default=8.0, help="seconds measured per case")
    parser.add_argument("--feed", help=argparse.SUPPRESS)
    parser.add_argument("--keep", action="store_true", help="keep the logs")
    parser.add_argument("--cases", type=int, default=len(CASES), help="run only the first N cases")
    args = parser.parse_args()
    if args.feed:
        feed(args.feed)
        return
    run = benchlib.Run("ros2_gateway")
    rows = []
    tmp = tempfile.mkdtemp(prefix="bench-ros2-")
    try:
        for robots, rate_hz in CASES[: args.cases]:
            benchlib.wait_until_quiet(max_wait_s=10.0)
            row = measure(robots, rate_hz, args.window, Path(tmp))
            cpu, per_robot, rate = row["gateway_cpu_percent"], row["cpu_percent_per_robot"], row["messages_per_s"]
            line = f"{cpu:.1f} % of a core, {per_robot:.3f} % a robot, {rate:.0f} msg/s"
            print(f"  {robots} robots at {rate_hz:g} Hz: {line}", flush=True)
            rows.append(row)
    finally:
        if args.keep:
            print(f"logs in {tmp}")
        else:
            shutil.rmtree(tmp)
    summary = ", ".join(f"{r['robots']}@{r['rate_hz']:g}Hz {r['cpu_percent_per_robot']:.2f} %/robot" for r in rows)
    run.finish({"cases": rows}, f"gateway CPU per robot: {summary}")


if __name__ == "__main__":
    main()
