"""Watching: what a recorder and a live view cost a running fleet, and what they miss.

Each case launches a fleet (`fleet launch`, sim bridges; 9 robots one process each, larger ones in
`fleet host` processes) and, once it has set off, measures three windows one after the other:
- alone: the robots' missed periods and slowest step rate, from their own statuses (as scale.py);
- recording: a `fleet record` started as `fleet launch --record` starts it (its own session, so
  it puts its scheduling group below the robots'); its CPU (utime + stime over the window, as a
  share of one core), the messages it received a second, and, from the metadata of the file it
  finished, the poses that reached it against those the robots put by their period counts; the
  fleet's missed periods and slowest rate meanwhile;
- viewing: a `fleet view` started the same way with a Foxglove WebSocket client subscribed to
  `/scene`, `/tf` and `/formation_error`; the view's CPU, the scenes the client got a second and
  the robots in the last one; the fleet's missed periods and slowest rate meanwhile.
`--recorder-python` runs another checkout's recorder (its `.venv/bin/python`, from that checkout's
directory) in the same place, for a before/after pair.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import struct
import subprocess
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import benchlib
import zenoh
from fleet_harness import free_tcp_port, launched, processes_mentioning, write_config
from floor import cpu_seconds
from mcap.reader import make_reader

from fleet.config import load_config
from fleet.contract.wire import Mission, Status, WireError, decode
from fleet.ops.process import LAUNCHER_PID_ENV
from fleet.ops.status import loop_rate_hz
from fleet.runtime.zenoh_session import open_session

# FOLLOWERS per sub-leader (3 sub-leaders) x robots per process
CASES = {9: (2, 1), 100: (32, 10), 508: (168, 127), 1000: (332, 250)}


class Statuses:
    """Every robot's statuses; per window, each robot's first and last."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.window: dict[str, tuple[Status, Status]] = {}
        self.measuring = False
        self.mission: list[float] = []

    def on_status(self, sample: zenoh.Sample) -> None:
        try:
            status = decode(Status, sample.payload.to_bytes())
        except WireError:
            return
        who = str(sample.key_expr).split("/status/", 1)[1]
        with self.lock:
            if self.measuring:
                self.window[who] = (self.window.get(who, (status,))[0], status)

    def on_mission(self, sample: zenoh.Sample) -> None:
        try:
            self.mission.append(decode(Mission, sample.payload.to_bytes()).t0)
        except WireError:
            pass

    def measure(self, window_s: float, rate_hz: float) -> dict[str, Any]:
        with self.lock:
            self.window, self.measuring = {}, True
        time.sleep(window_s)
        with self.lock:
            self.measuring = False
            pairs = dict(self.window)
        missed = {who: b.missed_periods - a.missed_periods for who, (a, b) in pairs.items()}
        rates = sorted(r for a, b in pairs.values() if (r := loop_rate_hz(a, b)) is not None)
        periods = window_s * rate_hz
        return {
            "robots_heard": len(pairs),
            "missed_fraction_mean": round(sum(missed.values()) / max(1, len(missed)) / periods, 5),
            "missed_fraction_worst": round(max(missed.values(), default=0) / periods, 5),
            "rate_hz_slowest": round(rates[0], 2) if rates else None,
            "rate_hz_median": round(rates[len(rates) // 2], 2) if rates else None,
        }


def _own_session(argv: list[str], out: Path, python: str | None = None) -> subprocess.Popen[bytes]:
    """A watcher as `fleet launch` starts one: its own session, told the launcher's pid (so it lowers its group)."""
    env = dict(os.environ, **{LAUNCHER_PID_ENV: str(os.getpid())})
    command = benchlib.fleet_argv(*argv)
    root = benchlib.REPO
    if python is not None:  # `-m fleet` imports the package of the working directory: that checkout's
        # (absolute, not resolved: a venv's python is a link to the system's, far from its checkout)
        command[0], root = python, Path(python).absolute().parents[2]
    with out.open("wb") as log:
        return subprocess.Popen(
            command, cwd=root, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
        )


def _stop(process: subprocess.Popen[bytes]) -> int:
    process.send_signal(signal.SIGINT)
    try:
        return process.wait(timeout=60)
    except subprocess.TimeoutExpired:
        process.kill()
        return process.wait()


def _recording_figures(path: Path) -> dict[str, Any]:
    """What the finished file holds and what its metadata says (the recorder's own counts)."""
    with path.open("rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    counts: dict[str, int] = {}
    if summary is not None and summary.statistics is not None:
        for cid, n in summary.statistics.channel_message_counts.items():
            topic = summary.channels[cid].topic
            family = topic.split("/")[2] if topic.startswith("fleet/") else topic
            counts[family] = counts.get(family, 0) + n
    figures: dict[str, Any] = {"file_mb": round(path.stat().st_size / 1e6, 1), "messages_by_family": counts}
    recorded = metadata.get("fleet-recording")
    if recorded:
        totals = json.loads(recorded["totals"])
        figures["totals"] = totals
        ran_s = float(recorded["ended_s"]) - float(recorded["started_s"])
        figures["received_per_s"] = round(totals["received"] / ran_s) if ran_s > 0 else None
        figures["metadata_agrees"] = totals["written"] == sum(counts.values())
        if totals.get("poses_expected"):
            figures["poses_recorded_fraction"] = round(totals["poses_arrived"] / totals["poses_expected"], 5)
    return figures


def _client(port: int, stop: threading.Event, got: dict[str, Any]) -> None:
    """A Foxglove WebSocket client subscribed to the scene's topics, counting what it gets."""
    from websockets.sync.client import connect

    deadline = time.monotonic() + 60
    while True:
        try:
            client = connect(
                f"ws://127.0.0.1:{port}",
                subprotocols=["foxglove.websocket.v1", "foxglove.sdk.v1"],  # type: ignore[list-item]
                open_timeout=5,
                max_size=None,
            )
            break
        except OSError:
            if time.monotonic() > deadline or stop.is_set():
                return
            time.sleep(0.5)
    with client:
        subscribed = False
        while not stop.is_set():
            try:
                message = client.recv(timeout=1)
            except TimeoutError:
                continue
            if isinstance(message, str):
                doc = json.loads(message)
                if doc.get("op") == "advertise" and not subscribed:
                    wanted = [c for c in doc["channels"] if c["topic"] in ("/scene", "/tf", "/formation_error")]
                    subs = [{"id": k, "channelId": c["id"]} for k, c in enumerate(wanted)]
                    client.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                    got["topics"] = {k: c["topic"] for k, c in enumerate(wanted)}
                    subscribed = True
            elif message[0] == 0x01:
                sub_id = struct.unpack_from("<I", message, 1)[0]
                topic = got.get("topics", {}).get(sub_id, "?")
                got.setdefault("frames", {}).setdefault(topic, []).append((time.monotonic(), len(message)))
                if topic == "/tf":
                    got["last_tf_bytes"] = len(message)


def measure(
    robots: int, window_s: float, rate_hz: float, directory: Path, recorder_python: str | None
) -> dict[str, Any]:
    followers, per_process = CASES[robots]
    data = benchlib.fleet_dict(
        [3, followers] if robots != 9 else [2, 3],
        rate_hz=rate_hz,
        fleet={"robots_per_process": per_process, "start_timeout_s": 100.0},
    )
    config_path = write_config(directory, data)
    config = load_config(config_path)
    assert len(config.robot_labels()) == robots, len(config.robot_labels())
    row: dict[str, Any] = {"robots": robots, "robots_per_process": per_process, "window_s": window_s}
    statuses = Statuses()
    with launched(config_path, log_dir=directory / f"logs-{robots}") as launcher:
        with open_session(config.zenoh, wait_s=30.0) as session:
            session.declare_subscriber(f"fleet/{config.fleet.name}/status/**", statuses.on_status)
            session.declare_subscriber(f"fleet/{config.fleet.name}/mission", statuses.on_mission)
            deadline = time.monotonic() + 150
            while not statuses.mission and time.monotonic() < deadline and launcher.poll() is None:
                time.sleep(0.2)
            if not statuses.mission:
                row["error"] = "the fleet never set off"
                return row
            time.sleep(3.0)
            everyone = processes_mentioning(str(config_path))
            fleet_pids = [pid for pid, _ in everyone]
            router_pids = [pid for pid, command in everyone if " router " in f" {command} "]
            before, router_before = cpu_seconds(fleet_pids), cpu_seconds(router_pids)
            row["alone"] = statuses.measure(window_s, rate_hz)
            row["alone"]["fleet_cores"] = round((cpu_seconds(fleet_pids) - before) / window_s, 3)
            row["alone"]["router_cores"] = round((cpu_seconds(router_pids) - router_before) / window_s, 3)
            row["alone"]["load_1min"] = benchlib.loadavg()[0]

            path = directory / f"watch-{robots}.mcap"
            recorder = _own_session(
                ["record", str(config_path), "-o", str(path)], directory / "recorder.log", recorder_python
            )
            time.sleep(4.0)  # its session open, its subscriptions matched, every process's batch flowing
            cpu0, fleet0, router0 = cpu_seconds([recorder.pid]), cpu_seconds(fleet_pids), cpu_seconds(router_pids)
            row["recording"] = statuses.measure(window_s, rate_hz)
            row["recording"]["recorder_cores"] = round((cpu_seconds([recorder.pid]) - cpu0) / window_s, 3)
            row["recording"]["fleet_cores"] = round((cpu_seconds(fleet_pids) - fleet0) / window_s, 3)
            row["recording"]["router_cores"] = round((cpu_seconds(router_pids) - router0) / window_s, 3)
            row["recording"]["load_1min"] = benchlib.loadavg()[0]
            started = time.monotonic()
            _stop(recorder)
            row["recording"]["recorder_exit_s"] = round(time.monotonic() - started, 1)
            tail = (directory / "recorder.log").read_text().strip().splitlines()
            row["recording"]["recorder_said"] = tail[-1][-400:] if tail else ""
            try:
                row["recording"].update(_recording_figures(path))
            except Exception as error:  # a file the older recorder left without what this reads
                row["recording"]["file_error"] = repr(error)

            port = free_tcp_port()
            view = _own_session(["view", str(config_path), "--port", str(port)], directory / "view.log")
            got: dict[str, Any] = {}
            done = threading.Event()
            client = threading.Thread(target=_client, args=(port, done, got), daemon=True)
            client.start()
            time.sleep(6.0)
            cpu0, fleet0, router0 = cpu_seconds([view.pid]), cpu_seconds(fleet_pids), cpu_seconds(router_pids)
            start_mark = time.monotonic()
            row["viewing"] = statuses.measure(window_s, rate_hz)
            end_mark = time.monotonic()
            row["viewing"]["view_cores"] = round((cpu_seconds([view.pid]) - cpu0) / window_s, 3)
            row["viewing"]["fleet_cores"] = round((cpu_seconds(fleet_pids) - fleet0) / window_s, 3)
            row["viewing"]["router_cores"] = round((cpu_seconds(router_pids) - router0) / window_s, 3)
            row["viewing"]["load_1min"] = benchlib.loadavg()[0]
            done.set()
            client.join(timeout=5)
            frames = [t for t, _ in got.get("frames", {}).get("/scene", []) if start_mark <= t <= end_mark]
            row["viewing"]["scenes_per_s"] = round(len(frames) / (end_mark - start_mark), 2)
            row["viewing"]["last_tf_bytes"] = got.get("last_tf_bytes")
            _stop(view)
    benchlib.assert_gone(str(config_path))
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--robots", default="9,100,508,1000", help="fleet sizes, of " + ", ".join(map(str, CASES)))
    parser.add_argument("--window", type=float, default=10.0)
    parser.add_argument("--rate-hz", type=float, default=50.0)
    parser.add_argument("--recorder-python", help="run `fleet record` with this interpreter (another checkout)")
    parser.add_argument("--name", default="watch", help="results file bench/results/NAME.json")
    args = parser.parse_args()
    run = benchlib.Run(args.name)
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-watch-") as tmp:
        for robots in (int(n) for n in args.robots.split(",")):
            row = {
                **benchlib.wait_until_quiet(),
                **measure(robots, args.window, args.rate_hz, Path(tmp), args.recorder_python),
            }
            rows.append(row)
            print(f"  {json.dumps(row)}", flush=True)
    summary = "; ".join(_line(r) for r in rows)
    run.finish({"cases": rows, "recorder_python": args.recorder_python}, summary)


def _line(row: dict[str, Any]) -> str:
    if "error" in row:
        return f"{row['robots']} robots: {row['error']}"
    alone, rec, view = row["alone"], row["recording"], row["viewing"]
    return (
        f"{row['robots']} robots: missed worst alone {100 * alone['missed_fraction_worst']:.2f} %, "
        f"recording {100 * rec['missed_fraction_worst']:.2f} % (recorder {rec['recorder_cores']:.2f} cores, "
        f"poses {100 * rec.get('poses_recorded_fraction', float('nan')):.2f} %), "
        f"viewing {100 * view['missed_fraction_worst']:.2f} % (view {view['view_cores']:.2f} cores, "
        f"{view['scenes_per_s']:.1f} scenes/s)"
    )


if __name__ == "__main__":
    main()
