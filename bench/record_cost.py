"""Where a recorded message's CPU goes: the publisher, the router, the recorder; express or batched.

A router, one publisher process putting poses and references on `--keys` keys at `--rate` messages a
second in all (as a host's robots put them: DROP, express or not), and a `fleet record` (this
checkout's, or `--recorder-python`'s) subscribed to everything: CPU seconds per message of each
process over `--window` seconds, and the messages the recorder wrote. No fleet: the figures are per
message, so they scale to a fleet by its messages a second (two per robot and period).
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import benchlib
import zenoh
from agent_cost import thread_seconds
from fleet_harness import write_config
from floor import cpu_seconds
from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader

from fleet.config import load_config
from fleet.contract.keys import Keys
from fleet.contract.wire import Pose, Reference, encode_fields
from fleet.core.hierarchy import Label
from fleet.runtime.zenoh_session import open_session


def publish(config_path: str, keys: int, rate: float, express: bool) -> None:
    """The publisher process: half the keys poses, half references, of robots 2/0/k."""
    config = load_config(config_path)
    names = Keys(config.fleet.name)
    with open_session(config.zenoh) as session:
        drop = zenoh.CongestionControl.DROP
        publishers = []
        for k in range(keys // 2):
            label = Label(2, 0, k + 1)
            publishers.append(
                (session.declare_publisher(names.pose(label), congestion_control=drop, express=express), Pose)
            )
            publishers.append(
                (session.declare_publisher(names.reference(label), congestion_control=drop, express=express), Reference)
            )
        period = len(publishers) / rate
        next_s = time.monotonic()
        while True:
            t = time.time()
            for k, (publisher, model) in enumerate(publishers):
                count = 6 if model is Pose else 13
                publisher.put(encode_fields(model, (t, float(k), *([0.5] * (count - 2)), 0.0)))
            next_s += period
            time.sleep(max(0.0, next_s - time.monotonic()))


def measure(
    keys: int, rate: float, window_s: float, express: bool, python: str | None, directory: Path
) -> dict[str, Any]:
    data = benchlib.fleet_dict([2, max(1, keys // 4)])
    config_path = write_config(directory, data)
    out = directory / "recorder.log"
    with benchlib.Router(config_path, directory / "router.log") as router:
        publisher = subprocess.Popen(
            [sys.executable, __file__, "--publish", str(config_path), "--keys", str(keys), "--rate", str(rate)]
            + (["--express"] if express else []),
            cwd=benchlib.REPO,
        )
        command = benchlib.fleet_argv("record", str(config_path), "-o", str(directory / "cost.mcap"))
        root = benchlib.REPO
        if python is not None:  # `-m fleet` imports the package of the working directory: that checkout's
            command[0], root = python, Path(python).absolute().parents[2]
        with out.open("wb") as log:
            recorder = subprocess.Popen(command, cwd=root, stdout=log, stderr=subprocess.STDOUT)
        try:
            time.sleep(4.0)
            pids = {"router": router.process.pid, "publisher": publisher.pid, "recorder": recorder.pid}
            before = {name: cpu_seconds([pid]) for name, pid in pids.items()}
            threads_before = thread_seconds(recorder.pid)
            load, start_s = benchlib.loadavg()[0], time.time()
            time.sleep(window_s)
            after = {name: cpu_seconds([pid]) for name, pid in pids.items()}
            threads_after = thread_seconds(recorder.pid)
            end_s = time.time()
        finally:
            recorder.send_signal(signal.SIGINT)
            recorder.wait(timeout=30)
            benchlib.stop_process(publisher)
    said = out.read_text().strip().splitlines()
    messages = _recorded_between(directory / "cost.mcap", start_s, end_s)
    return {
        "keys": keys,
        "rate_per_s": rate,
        "express": express,
        "recorder_python": python,
        "load_1min": load,
        "recorded_per_s": round(messages / (end_s - start_s)),
        "us_per_message": {name: round(1e6 * (after[name] - before[name]) / messages, 2) for name in pids},
        "recorder_us_per_message_by_thread": {
            kind: round(1e6 * (threads_after[kind] - threads_before[kind]) / messages, 2) for kind in threads_after
        },
        "cores": {name: round((after[name] - before[name]) / window_s, 3) for name in pids},
        "recorder_said": said[-1][-300:] if said else "",
    }


def _recorded_between(path: Path, start_s: float, end_s: float) -> int:
    """Messages on the fleet's keys the recording logged between two instants (what the recorder took)."""
    count = 0
    with path.open("rb") as stream:
        try:
            for _schema, channel, message in NonSeekingReader(stream).iter_messages(log_time_order=False):
                if channel.topic.startswith("fleet/") and start_s <= message.log_time * 1e-9 <= end_s:
                    count += 1
        except EndOfFile:
            pass
    return max(1, count)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--keys", type=int, default=1000)
    parser.add_argument("--rate", type=float, default=20000.0, help="messages a second, all keys together")
    parser.add_argument("--window", type=float, default=8.0)
    parser.add_argument("--recorder-python", help="run `fleet record` with this interpreter (another checkout)")
    parser.add_argument("--publish", metavar="CONFIG", help=argparse.SUPPRESS)
    parser.add_argument("--express", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.publish:
        publish(args.publish, args.keys, args.rate, args.express)
        return
    run = benchlib.Run("record_cost")
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-record-cost-") as tmp:
        for python in (None, args.recorder_python) if args.recorder_python else (None,):
            for express in (True, False):
                benchlib.wait_until_quiet(max_wait_s=20.0)
                rows.append(measure(args.keys, args.rate, args.window, express, python, Path(tmp)))
                print(f"  {json.dumps(rows[-1])}", flush=True)
    summary = "; ".join(
        f"{'before' if r['recorder_python'] else 'this'} recorder, {'express' if r['express'] else 'batched'}: "
        + ", ".join(f"{name} {us:.1f}" for name, us in r["us_per_message"].items())
        + f" us/message at {r['recorded_per_s']}/s"
        for r in rows
    )
    run.finish({"cases": rows}, summary)


if __name__ == "__main__":
    main()
