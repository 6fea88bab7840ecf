"""Chaos: a fleet under `fleet launch --record` while a seeded schedule breaks it, and what it cost.

Every 20-60 s (seeded) one of: SIGKILL a random agent; SIGSTOP one for 2-5 s; SIGKILL the router;
cut one robot's link for 3 s (its agent reaches the router through the link emulator,
tests/link_emulator.py, by a `[zenoh.sites."L/I/J"]` that `fleet launch` gives it); step a robot's
wall clock by 0.5-5 s either way (bench/chaos_clock/sitecustomize.py, not a product hook); publish
50 garbage payloads on a random key of the fleet. The launcher restarts what dies
(`[fleet] restart = "on-failure"`).

Afterwards the recording (every segment the recorder wrote, `run.mcap`, `run.1.mcap`, ...) is read
once, in order: per event, when the robot's token came back and when it (and every robot) was back
within 5 cm of its slot for a second on end (`fleet_harness.slot_distance` of each pose and its
robot's newest reference); the slot error between events; gaps in each robot's recorded poses and
whether an event explains them; the closest two robots ever came. Each process's memory is sampled
every 10 s while it runs, and its growth per hour fitted over its life after the first two minutes.
Any process left after the launcher has ended is listed. Results go to bench/results/chaos.json
(keyed by config), a table to stdout (docs/faults.md).

    nice -n 10 .venv/bin/python bench/chaos.py --config configs/example1.toml --duration 600 --seed 1
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import signal
import subprocess
import time
import tomllib
from dataclasses import asdict, dataclass, field
from itertools import combinations, pairwise
from pathlib import Path
from typing import Any

import benchlib
from fleet_harness import REPO, fleet_cmd, processes_mentioning, robot_pids, slot_distance, write_config
from link_emulator import LinkEmulator
from loopback_ports import free_tcp_port
from mcap.exceptions import McapError
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from pydantic import ValidationError

from fleet.config import FleetConfig, load_config
from fleet.contract.keys import Keys
from fleet.contract.wire import Liveliness, Mission, Pose, Reference, decode
from fleet.ops.launch import segment_path
from fleet.runtime.zenoh_session import get_all, open_session

KINDS = ("kill", "stop", "router", "cut", "clock", "garbage")
SLOT_BOUND_M = 0.05
HOLD_S = 1.0
"""A robot is back on its slot once within SLOT_BOUND_M for this long on end."""
FIRST_BACKOFF_S = 1.0
"""`fleet launch`'s first restart delay (fleet.ops.supervision.Backoff): kills minutes apart each meet it."""
GAP_S = 0.5
"""A pause in a robot's recorded poses longer than this is a gap."""
QUIET_AFTER_S = 5.0
"""The slot error between events counts from this long after every robot was back on its slot."""
MEMORY_PERIOD_S = 10.0
WARM_UP_S = 120.0
"""A process's memory growth is fitted after this much of its life (imports, caches, zenoh's pools)."""
MIN_FIT_S = 600.0
"""Only a process up this long has its growth per hour fitted: over minutes, a restarted router's
pools filling look like a hundred megabytes an hour."""
CLOCK_DIR_ENV = "CHAOS_CLOCK_DIR"


@dataclass
class Event:
    at_s: float
    """Seconds after the fleet set off."""
    kind: str
    robot: str = ""
    """The robot it is done to ("" for the router and garbage)."""
    duration_s: float = 0.0
    detail: str = ""
    wall_s: float = 0.0
    """When it was done (UNIX seconds), filled in as it happens."""


def schedule(seed: int, duration_s: float, labels: list[str], cut_robot: str) -> list[Event]:
    """The seeded events of a run: one every 20-60 s from the start, each of a random kind."""
    rng = random.Random(seed)
    events, at_s = [], 0.0
    while True:
        at_s += rng.uniform(20.0, 60.0)
        if at_s > duration_s - 20.0:
            return events
        kind = rng.choice(KINDS)
        robot = {"router": "", "garbage": "", "cut": cut_robot}.get(kind, rng.choice(labels))
        duration = {"stop": rng.uniform(2.0, 5.0), "cut": 3.0}.get(kind, 0.0)
        detail = ""
        if kind == "clock":
            detail = f"{rng.choice((-1, 1)) * rng.uniform(0.5, 5.0):+.2f}"
        elif kind == "garbage":
            detail = rng.choice(("pose", "reference", "status", "formation", "mission"))
            robot = rng.choice(labels) if detail in ("pose", "reference", "status") else ""
        events.append(Event(round(at_s, 1), kind, robot, round(duration, 2), detail))


# ----- the run -------------------------------------------------------------------------------------
@dataclass
class Chaos:
    config_path: Path
    config: FleetConfig
    directory: Path
    emulator: LinkEmulator
    launcher: subprocess.Popen[bytes]
    memory: dict[str, list[tuple[float, float]]] = field(default_factory=dict)
    """Per process (name and pid), (seconds since the fleet set off, RSS MB)."""
    clock_steps: dict[str, float] = field(default_factory=dict)

    def pid_of(self, robot: str) -> int | None:
        return robot_pids(self.config_path).get(robot)

    def router_pid(self) -> int | None:
        found = [pid for pid, cmd in processes_mentioning(str(self.config_path)) if " router " in f" {cmd} "]
        return found[0] if found else None

    def do(self, event: Event, session: Any, rng: random.Random) -> None:
        """Carry out `event` (blocking for its duration)."""
        event.wall_s = time.time()
        if event.kind in ("kill", "stop"):
            pid = self.pid_of(event.robot)
            if pid is None:
                event.detail = "no process (restarting)"
                return
            if event.kind == "kill":
                os.kill(pid, signal.SIGKILL)
                return
            os.kill(pid, signal.SIGSTOP)
            time.sleep(event.duration_s)
            os.kill(pid, signal.SIGCONT)
        elif event.kind == "router":
            pid = self.router_pid()
            if pid is None:
                event.detail = "no router (restarting)"
                return
            os.kill(pid, signal.SIGKILL)
        elif event.kind == "cut":
            self.emulator.cut()
            time.sleep(event.duration_s)
            self.emulator.restore()
        elif event.kind == "clock":
            name = event.robot.replace("/", "-")
            self.clock_steps[name] = self.clock_steps.get(name, 0.0) + float(event.detail)
            (self.directory / "clock" / name).write_text(f"{self.clock_steps[name]:.6f}\n")
        elif event.kind == "garbage":
            keys = Keys(self.config.fleet.name)
            key = {
                "pose": lambda: keys.pose(_label(event.robot)),
                "reference": lambda: keys.reference(_label(event.robot)),
                "status": lambda: keys.status(_label(event.robot)),
                "formation": lambda: keys.formation(rng.randint(1, len(self.config.levels))),
                "mission": lambda: keys.mission,
            }[event.detail]()
            for _ in range(50):
                session.put(key, rng.randbytes(rng.randint(1, 200)))
                time.sleep(0.02)
            event.detail = f"50 payloads on {key.removeprefix(f'fleet/{self.config.fleet.name}/')}"

    def sample_memory(self, t_s: float) -> None:
        for pid, cmdline in processes_mentioning(str(self.config_path)):
            try:
                rss_kb = next(
                    int(line.split()[1])
                    for line in Path(f"/proc/{pid}/status").read_text().splitlines()
                    if line.startswith("VmRSS:")
                )
            except (OSError, StopIteration, ValueError):
                continue
            self.memory.setdefault(f"{_process_name(cmdline)} pid {pid}", []).append((t_s, rss_kb / 1024.0))


def _label(text: str) -> Any:
    from fleet.core.hierarchy import Label

    return Label.parse(text)


def _process_name(cmdline: str) -> str:
    words = cmdline.split()
    for flag in ("--robot", "--robots"):
        if flag in words:
            return f"{words[words.index('-m') + 2]} {words[words.index(flag) + 1]}"
    for name in ("launch", "router", "record", "sitl"):
        if name in words:
            return name
    return words[0]


def _mission_t0(session: Any, keys: Keys, timeout_s: float) -> float:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for reply in get_all(session, keys.mission, 1.0).wait(2.0):
            if reply.ok is not None:
                return decode(Mission, reply.ok.payload.to_bytes()).t0
        time.sleep(0.5)
    raise RuntimeError(f"the fleet did not set off within {timeout_s:.0f} s")


def run(base: Path, duration_s: float, seed: int, directory: Path) -> dict[str, Any]:
    """One chaos run of the config `base`; its results."""
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "clock").mkdir(exist_ok=True)
    data = tomllib.loads(base.read_text())
    probe = load_config(base)
    labels = [str(label) for label in probe.robot_labels()]
    cut_robot = labels[-1]
    emulator_port = free_tcp_port()
    site = {cut_robot: {"connect": [f"tcp/127.0.0.1:{emulator_port}"]}}
    config_path = write_config(directory, data, zenoh={"sites": site})
    config = load_config(config_path)
    router_port = int(config.zenoh.router.rsplit(":", 1)[1])
    events = schedule(seed, duration_s, labels, cut_robot)
    record = directory / "run.mcap"
    path = os.pathsep.join([str(benchlib.BENCH / "chaos_clock"), os.environ.get("PYTHONPATH", "")])
    env = dict(os.environ, PYTHONPATH=path)
    env[CLOCK_DIR_ENV] = str(directory / "clock")
    rng = random.Random(f"{seed}/garbage")
    emulator = LinkEmulator(router_port, listen_port=emulator_port, seed=seed, max_duration_s=duration_s + 900.0)
    emulator.start()
    log = (directory / "launch.log").open("wb")
    launcher = subprocess.Popen(
        fleet_cmd("launch", str(config_path), "--record", str(record), "--log-dir", str(directory / "logs")),
        cwd=REPO,
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    chaos = Chaos(config_path, config, directory, emulator, launcher)
    left: list[tuple[int, str]] = []
    try:
        with open_session(config.zenoh, wait_s=30.0) as session:
            t0 = _mission_t0(session, Keys(config.fleet.name), config.fleet.start_timeout_s + 60.0)
            pending = list(events)
            next_memory = 0.0
            while (now_s := time.time() - t0) < duration_s:
                if launcher.poll() is not None:
                    raise RuntimeError(f"fleet launch ended early with {launcher.returncode}")
                if now_s >= next_memory:
                    chaos.sample_memory(now_s)
                    next_memory = now_s + MEMORY_PERIOD_S
                if pending and now_s >= pending[0].at_s:
                    event = pending.pop(0)
                    chaos.do(event, session, rng)
                    print(f"  {now_s:7.1f} s {event.kind:8} {event.robot:6} {event.detail}", flush=True)
                time.sleep(0.2)
    finally:
        benchlib.stop_process(launcher, timeout_s=30.0)
        log.close()
        deadline = time.monotonic() + 15.0
        while (left := processes_mentioning(str(config_path))) and time.monotonic() < deadline:
            time.sleep(0.2)
        emulator.close()
    segments = [record] + [Path(segment_path(str(record), n)) for n in range(1, 1000)]
    segments = [s for s in segments if s.exists()]
    analysis = analyse(config, segments, events, t0, duration_s)
    return {
        "config": str(base),
        "robots": len(labels),
        "seed": seed,
        "duration_s": duration_s,
        "cut_robot": cut_robot,
        "segments": [s.name for s in segments],
        "events": analysis.pop("events"),
        **analysis,
        "memory": memory_growth(chaos.memory),
        "left_after_end": [cmd for _, cmd in left],
        "restarts_logged": _restarts_logged(directory / "launch.log"),
    }


def _restarts_logged(path: Path) -> int:
    return sum(" started again (restart " in line for line in path.read_text(errors="replace").splitlines())


# ----- what the recording says ---------------------------------------------------------------------
@dataclass
class Track:
    """One robot's recorded poses: log times, slot errors (at the pose's time), token changes."""

    pose_log_s: list[float] = field(default_factory=list)
    error_t_s: list[float] = field(default_factory=list)
    error_m: list[float] = field(default_factory=list)
    alive: list[tuple[float, bool]] = field(default_factory=list)
    reference: Reference | None = None
    pose: Pose | None = None


def read_tracks(config: FleetConfig, segments: list[Path]) -> tuple[dict[str, Track], dict[str, Any]]:
    """Stream every segment once: each robot's track, and the closest any two robots came."""
    keys = Keys(config.fleet.name)
    labels = [str(label) for label in config.robot_labels()]
    tracks = {label: Track() for label in labels}
    prefixes = {kind: f"fleet/{config.fleet.name}/{kind}/" for kind in ("pose", "reference", "alive")}
    closest: dict[str, Any] = {"distance_m": math.inf, "pair": None, "t_s": None}
    limit_m = config.robot.min_separation_m or 0.5
    below: list[dict[str, Any]] = []
    next_check = 0.0
    for segment in segments:
        channels: dict[int, Channel] = {}
        with segment.open("rb") as stream:
            try:
                for record in StreamReader(stream, skip_magic=False).records:
                    if isinstance(record, Channel):
                        channels[record.id] = record
                        continue
                    if not isinstance(record, Message) or record.channel_id not in channels:
                        continue
                    topic = channels[record.channel_id].topic
                    kind = next((k for k, p in prefixes.items() if topic.startswith(p)), None)
                    if kind is None:
                        continue
                    track = tracks.get(topic.removeprefix(prefixes[kind]))
                    if track is None:
                        continue
                    log_s = record.log_time / 1e9
                    try:
                        if kind == "reference":
                            track.reference = Reference.model_validate_json(record.data)
                        elif kind == "alive":
                            track.alive.append((log_s, Liveliness.model_validate_json(record.data).alive))
                        else:
                            pose = Pose.model_validate_json(record.data)
                            track.pose = pose
                            track.pose_log_s.append(log_s)
                            ref = track.reference
                            if ref is not None and 0.0 <= pose.t - ref.t < 0.1:
                                track.error_t_s.append(pose.t)
                                track.error_m.append(slot_distance(pose, ref))
                    except ValidationError:
                        continue
                    if log_s >= next_check:  # the closest pair, ten times a second
                        next_check = log_s + 0.1
                        fresh = [
                            (label, t.pose) for label, t in tracks.items() if t.pose and t.pose_log_s[-1] > log_s - 0.2
                        ]
                        for (a, pa), (b, pb) in combinations(fresh, 2):
                            d = math.hypot(pa.x - pb.x, pa.y - pb.y)  # type: ignore[union-attr]
                            if d < closest["distance_m"]:
                                closest = {"distance_m": round(d, 3), "pair": [a, b], "t_s": round(log_s, 1)}
                            if d < limit_m and len(below) < 100:
                                below.append({"pair": [a, b], "distance_m": round(d, 3), "t_s": round(log_s, 1)})
            except (McapError, EOFError):
                pass  # a segment cut short by its recorder's end: what came before counts
    del keys
    return tracks, {"closest": closest, "limit_m": limit_m, "below_limit": below}


def _back_on_slot(track: Track, from_s: float, until_s: float) -> float | None:
    """The first time in [from_s, until_s) from which the robot stayed within SLOT_BOUND_M for HOLD_S."""
    since = None
    for t, e in zip(track.error_t_s, track.error_m, strict=True):
        if t < from_s:
            continue
        if t >= until_s:
            break
        if e >= SLOT_BOUND_M:
            since = None
        elif since is None:
            since = t
        elif t - since >= HOLD_S:
            return since
    return None


def _worst(track: Track, from_s: float, until_s: float) -> float:
    return max((e for t, e in zip(track.error_t_s, track.error_m, strict=True) if from_s <= t < until_s), default=0.0)


def analyse(
    config: FleetConfig, segments: list[Path], events: list[Event], t0: float, duration_s: float
) -> dict[str, Any]:
    tracks, separation = read_tracks(config, segments)
    end_s = t0 + duration_s
    rows = []
    recovered_until: list[tuple[float, float]] = []
    for k, event in enumerate(events):
        if not event.wall_s:
            continue
        until = events[k + 1].wall_s if k + 1 < len(events) and events[k + 1].wall_s else end_s
        start, after = event.wall_s, event.wall_s + event.duration_s
        row: dict[str, Any] = asdict(event)
        if event.kind == "kill" and event.robot:
            back = next((t for t, up in tracks[event.robot].alive if up and t > start), None)
            row["token_back_s"] = None if back is None else round(back - start, 2)
            after = back if back is not None else after
        robot_back = None
        if event.robot:
            on = _back_on_slot(tracks[event.robot], after, until)
            robot_back = None if on is None else round(on - start, 2)
        row["on_slot_s"] = robot_back
        per_robot = {label: _back_on_slot(t, after, until) for label, t in tracks.items()}
        row["fleet_on_slot_s"] = (
            None if any(v is None for v in per_robot.values()) else round(max(per_robot.values()) - start, 2)  # type: ignore[type-var]
        )
        row["not_back"] = [label for label, v in per_robot.items() if v is None]
        row["worst_m"] = round(max(_worst(t, start, until) for t in tracks.values()), 3)
        rows.append(row)
        settled = start + (row["fleet_on_slot_s"] if row["fleet_on_slot_s"] is not None else until - start)
        recovered_until.append((start, settled + QUIET_AFTER_S))
    between = _between_events(tracks, recovered_until, t0 + 30.0, end_s)
    outages = [(e.wall_s - 1.0, e.wall_s + e.duration_s + 15.0) for e in events if e.wall_s]
    gaps = _gaps(tracks, outages, t0, end_s)
    return {"events": rows, "between_events": between, "gaps": gaps, "separation": separation}


def _between_events(
    tracks: dict[str, Track], disturbed: list[tuple[float, float]], from_s: float, until_s: float
) -> dict[str, Any]:
    """The slot error of every pose outside the disturbed spans (each event until the fleet was back)."""
    errors = []
    for track in tracks.values():
        for t, e in zip(track.error_t_s, track.error_m, strict=True):
            if from_s <= t < until_s and not any(a <= t < b for a, b in disturbed):
                errors.append(e)
    return benchlib.percentiles(errors, 1e3) | {"unit": "mm"}


def _gaps(
    tracks: dict[str, Track], outages: list[tuple[float, float]], from_s: float, until_s: float
) -> dict[str, Any]:
    """Pauses over GAP_S in each robot's recorded poses; those no event explains are listed apart."""
    explained, unexplained = 0, []
    for label, track in tracks.items():
        times = [t for t in track.pose_log_s if from_s <= t <= until_s]
        for a, b in pairwise(times):
            if b - a > GAP_S:
                if any(lo <= a <= hi for lo, hi in outages):
                    explained += 1
                else:
                    unexplained.append({"robot": label, "from_s": round(a - from_s, 2), "gap_s": round(b - a, 2)})
    return {"during_events": explained, "outside_events": unexplained}


def memory_growth(memory: dict[str, list[tuple[float, float]]]) -> dict[str, Any]:
    """Per process: RSS at its first and last sample and its growth per hour (least squares after WARM_UP_S)."""
    rows = {}
    for name, samples in memory.items():
        start = samples[0][0]
        fit = [(t, m) for t, m in samples if t - start >= WARM_UP_S]
        slope = None
        if samples[-1][0] - start >= MIN_FIT_S:
            mt = sum(t for t, _ in fit) / len(fit)
            mm = sum(m for _, m in fit) / len(fit)
            var = sum((t - mt) ** 2 for t, _ in fit)
            slope = sum((t - mt) * (m - mm) for t, m in fit) / var * 3600.0 if var > 0 else None
        rows[name] = {
            "first_mb": round(samples[0][1], 1),
            "last_mb": round(samples[-1][1], 1),
            "lived_s": round(samples[-1][0] - start, 0),
            "growth_mb_per_h": None if slope is None else round(slope, 2),
            "samples": [[round(t, 0), round(m, 1)] for t, m in samples],
        }
    return rows


# ----- the report ----------------------------------------------------------------------------------
def verdicts(result: dict[str, Any]) -> list[str]:
    """The issue's bounds, judged on a run: a killed robot's token back within 5 s of its backoff and
    on its slot within 10 s of that; every robot back within 10 s of a router kill; no process
    growing more than 5 MB an hour; no pose gap outside the events; nothing left after the end."""
    kills = [r for r in result["events"] if r["kind"] == "kill" and r.get("token_back_s") is not None]
    missing = [r for r in result["events"] if r["kind"] == "kill" and r.get("token_back_s") is None]
    token_ok = [r for r in kills if r["token_back_s"] <= FIRST_BACKOFF_S + 5.0]
    slot_ok = [r for r in kills if r["on_slot_s"] is not None and r["on_slot_s"] - r["token_back_s"] <= 10.0]
    routers = [r for r in result["events"] if r["kind"] == "router"]
    router_ok = [r for r in routers if r["fleet_on_slot_s"] is not None and r["fleet_on_slot_s"] <= 10.0]
    growth = [(v["growth_mb_per_h"], k) for k, v in result["memory"].items() if v["growth_mb_per_h"] is not None]
    over = [f"{k} {g:+.1f}" for g, k in growth if g > 5.0]
    return [
        f"kills: token back within {FIRST_BACKOFF_S + 5.0:g} s in {len(token_ok)} of {len(kills) + len(missing)},"
        f" on its slot within 10 s after in {len(slot_ok)}",
        f"router kills: every robot on its slot within 10 s in {len(router_ok)} of {len(routers)}",
        f"memory: {len(over)} of {len(growth)} processes up {MIN_FIT_S / 60:.0f} min or more grew more than 5 MB/h"
        f"{': ' + ', '.join(over) if over else ''}",
        f"recording: {len(result['gaps']['outside_events'])} pose gaps outside the events",
        f"processes left after the end: {len(result['left_after_end'])}",
    ]


def table(result: dict[str, Any]) -> str:
    """The events as a markdown table, and a line each for the rest."""
    lines = [
        f"{result['config']}, {result['robots']} robots, seed {result['seed']}, {result['duration_s'] / 60:.0f} min",
        "",
        "| t s | event | robot | what | token back s | robot on slot s | every robot on slot s | worst m |",
        "|---|---|---|---|---|---|---|---|",
    ]

    def cell(value: Any) -> str:
        return "-" if value is None or value == "" else str(value)

    for row in result["events"]:
        what = row["detail"] or (f"{row['duration_s']:g} s" if row["duration_s"] else "")
        if row["kind"] == "stop":
            what = f"{row['duration_s']:g} s"
        lines.append(
            f"| {row['at_s']:.0f} | {row['kind']} | {cell(row['robot'])} | {cell(what)}"
            f" | {cell(row.get('token_back_s'))} | {cell(row['on_slot_s'])} | {cell(row['fleet_on_slot_s'])}"
            f" | {row['worst_m']:.3f} |"
        )
    growth = [(v["growth_mb_per_h"], k) for k, v in result["memory"].items() if v["growth_mb_per_h"] is not None]
    worst = max(growth, default=(None, "-"))
    between = result["between_events"]
    lines += [
        "",
        f"between events: slot error p50 {between.get('p50', '-')} mm, p99 {between.get('p99', '-')} mm,"
        f" max {between.get('max', '-')} mm over {between.get('n', 0)} poses",
        f"memory: largest growth {worst[0]} MB/h ({worst[1]}) of {len(growth)} processes fitted",
        f"recording: segments {', '.join(result['segments'])}; {result['gaps']['during_events']} pose gaps > {GAP_S} s"
        f" during events, {len(result['gaps']['outside_events'])} outside",
        f"closest two robots: {result['separation']['closest']['distance_m']} m"
        f" ({result['separation']['closest']['pair']}); below {result['separation']['limit_m']} m:"
        f" {len(result['separation']['below_limit'])} times",
        f"left after the end: {len(result['left_after_end'])} processes; restarts logged: {result['restarts_logged']}",
        "",
        *verdicts(result),
    ]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", action="append", help="a fleet config (repeatable; default Example 1)")
    parser.add_argument("--duration", type=float, default=600.0, help="seconds of chaos per config (600)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--out", default=str(REPO / "out" / "chaos"), help="where the runs' files go")
    parser.add_argument("--table", action="store_true", help="print the tables of bench/results/chaos.json and exit")
    args = parser.parse_args()
    path = benchlib.RESULTS / "chaos.json"
    if args.table:
        for result in json.loads(path.read_text())["results"].values():
            print(table(result) + "\n")
        return
    configs = [Path(c) for c in (args.config or [REPO / "configs" / "example1.toml"])]
    bench = benchlib.Run("chaos")
    results: dict[str, Any] = json.loads(path.read_text())["results"] if path.exists() else {}
    summaries = []
    for config in configs:
        print(f"chaos: {config} for {args.duration:.0f} s, seed {args.seed}", flush=True)
        result = run(config, args.duration, args.seed, Path(args.out) / f"{config.stem}-{args.seed}")
        result["load_end"] = benchlib.loadavg()
        results[config.stem] = result
        print(table(result), flush=True)
        on_slot = [r["fleet_on_slot_s"] for r in result["events"]]
        slowest = max((math.inf if s is None else s for s in on_slot), default=0.0)  # 0.0 is back at once
        summaries.append(f"{config.stem}: {len(result['events'])} events, every robot back within {slowest} s")
    bench.finish(results, "; ".join(summaries))


if __name__ == "__main__":
    main()
