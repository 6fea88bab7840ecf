"""ArduPilot's own Rover SITL in the loop: three `rover-skid` instances driven by the fleet over MAVLink.

`python bench/ardurover.py --ardurover PATH/build/sitl/bin/ardurover` (or $ARDUROVER) runs, in a network
namespace of its own (root and iproute2; the instances bind 0.0.0.0 and ports 5760 + 10k), one fleet of a
leader on a 15 m circle at 0.8 m/s and two followers 2 m to either side, `[robot] min_separation_m = 0.5`
(safety on), each instance homed at its robot's slot. From the poses and references the fleet publishes:
- arming: from `fleet launch` to the leader's start (every vehicle booted, armed in GUIDED);
- circle: each robot's distance from its slot (its published reference), RMS over 25-45 s of the mission;
- change: level 1 turned by 0.6 rad and stretched to β = 1.5 over 4 s at 45 s: RMS and max over 45-57 s;
- safety: at 60 s level 1 β to 0.2 (the followers' slots 0.4 m from the leader's) on the wire, and an
  obstacle of 0.4 m on the leader's path 5 m ahead for 8 s; closest pair (59-71 s) and closest to the
  obstacle's edge while it binds (from its first put heard to its last + OBSTACLE_KEEP_S), against 0.5 m
  and 0.25 m, each with who and when; then undone.
Each robot's along/cross-track offset through the change and its slip (course less heading) go into the
JSON at 10 Hz. `--bridge`, `--safety`, `--gains`, `--sitl KEY=VALUE` set the config's tables.
`--response` instead drives one instance through speed and turn-rate steps and sines through the bridge
and reports its step times, steady-state ratios and each channel's fitted dead time and lag
(docs/ardurover.md). ArduRover is not on any package
index and CI cannot fetch it: this is a benchmark, not a test (docs/ardurover.md says how to build it).
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

import benchlib
import numpy as np
from fleet_harness import REPO, fleet_cmd, launched, terminate, watching, write_config

from fleet.config import FleetConfig, load_config
from fleet.contract.keys import Keys
from fleet.contract.wire import OBSTACLE_KEEP_S, FormationMsg, encode
from fleet.core.hierarchy import LEADER
from fleet.runtime.zenoh_session import open_session
from sim.geo import offset_to_latlon

SPEED_MPS = 0.8
RADIUS_M = 15.0
CIRCLE_S = (25.0, 45.0)
CHANGE_AT_S, CHANGE_S = 45.0, 4.0
CHANGE_WINDOW_S = (45.0, 57.0)
SAFETY_AT_S, SAFETY_S = 60.0, 8.0
END_S = 80.0
SEPARATION_M, OBSTACLE_RADIUS_M = 0.5, 0.4


def fleet_table(
    extra_bridge: dict[str, Any],
    kind: str = "mavlink",
    safety: dict[str, Any] | None = None,
    sitl: dict[str, Any] | None = None,
    gains: dict[str, Any] | None = None,
) -> dict[str, Any]:
    return {
        "safety": safety or {},
        "sitl": sitl or {},
        "gains": gains or {},
        "fleet": {"rate_hz": 20.0},
        "leader": {"path": "circle", "speed_mps": SPEED_MPS, "radius_m": RADIUS_M, "start": [0.0, 0.0, 0.0]},
        "levels": [{"children": 2, "offsets": [[0.0, 2.0], [0.0, -2.0]]}],
        "robot": {"max_speed_mps": 2.0, "max_omega_radps": 2.0, "min_separation_m": SEPARATION_M},
        "bridge": {"kind": kind, "url": "tcp:127.0.0.1:{port}", "on_stop": "hold", **extra_bridge},
    }


def start_rovers(
    binary: Path, config: FleetConfig, workdir: Path, count: int | None = None
) -> list[subprocess.Popen[bytes]]:
    """One rover-skid instance per robot (the first `count`), homed at its start pose, instance k on TCP 5760 + 10k."""
    params = binary.parents[3] / "Tools" / "autotest" / "default_params"
    defaults = f"{params / 'rover.parm'},{params / 'rover-skid.parm'}"
    rovers = []
    for number in range(len(config.robot_labels()) if count is None else count):
        x, y, theta = config.start_pose(number)
        lat, lon = offset_to_latlon(config.fleet.datum, y, x)
        heading = (90.0 - math.degrees(theta)) % 360.0
        home = workdir / f"rover{number}"
        home.mkdir(parents=True, exist_ok=True)
        args = [str(binary), "--model", "rover-skid", "--speedup", "1", f"-I{number}", "-w"]
        args += ["--home", f"{lat:.8f},{lon:.8f},584,{heading:.1f}", "--defaults", defaults]
        with (home / "out.log").open("wb") as out:
            rovers.append(subprocess.Popen(args, cwd=home, stdout=out, stderr=subprocess.STDOUT))
    return rovers


def formation(level: int, start_s: float, duration_s: float, phi: float = 0.0, beta: float = 1.0) -> bytes:
    """Level `level`'s transform φ, β (α = 1, γ = 0) from `start_s` over `duration_s`, as on the wire."""
    return encode(FormationMsg(phi=phi, alpha=1.0, beta=beta, gamma=0.0, start=start_s, duration=duration_s))


def errors_in(watcher: Any, labels: list[Any], t0: float, window: tuple[float, float]) -> np.ndarray:
    """(K, 4): robot number, along-track and cross-track (left) offset of every published pose in the window
    from its robot's slot (its newest reference at or before the pose, carried to the pose's time), and the
    pose's time after the fleet's start."""
    out = []
    with watcher.lock:
        series = [(list(watcher.poses[label]), list(watcher.references[label])) for label in labels]
    for number, (poses, references) in enumerate(series):
        ref_t = np.array([r.t for r in references])
        for pose in poses:
            if not t0 + window[0] <= pose.t < t0 + window[1]:
                continue
            k = int(np.searchsorted(ref_t, pose.t, side="right")) - 1
            if k < 0 or pose.t - ref_t[k] > 0.5:
                continue
            r, dt = references[k], pose.t - references[k].t
            dx = pose.x - (r.x + r.vx * dt + 0.5 * r.ax * dt * dt)
            dy = pose.y - (r.y + r.vy * dt + 0.5 * r.ay * dt * dt)
            heading = math.atan2(r.vy, r.vx) if math.hypot(r.vx, r.vy) > 1e-3 else r.theta
            c, s_ = math.cos(heading), math.sin(heading)
            out.append((number, c * dx + s_ * dy, -s_ * dx + c * dy, pose.t - t0))
    return np.array(out).reshape(-1, 4)


def slip_in(watcher: Any, labels: list[Any], t0: float, window: tuple[float, float]) -> dict[str, list[list[float]]]:
    """Per robot at 10 Hz over the window: t s, v m/s and ω rad/s as the vehicle reports them, and its course
    (the direction it moved over 0.2 s) less its heading, degrees: the slip the unicycle law does not know."""
    out: dict[str, list[list[float]]] = {}
    with watcher.lock:
        series = [sorted(watcher.poses[label], key=lambda p: p.t) for label in labels]
    for number, poses in enumerate(series):
        kept = [p for p in poses if t0 + window[0] - 0.2 <= p.t < t0 + window[1] + 0.2]
        t = np.array([p.t for p in kept])
        rows = []
        for at in np.arange(t0 + window[0], t0 + window[1], 0.1):
            a, b = int(np.searchsorted(t, at - 0.1)), int(np.searchsorted(t, at + 0.1))
            if a >= len(kept) or b >= len(kept) or b <= a:
                continue
            p, q = kept[a], kept[b]
            if math.hypot(q.x - p.x, q.y - p.y) < 0.02:
                continue
            course = math.atan2(q.y - p.y, q.x - p.x)
            heading = math.atan2(math.sin(p.theta) + math.sin(q.theta), math.cos(p.theta) + math.cos(q.theta))
            slip = math.degrees(math.remainder(course - heading, 2.0 * math.pi))
            rows.append([round(at - t0, 2), round(p.v, 3), round(p.omega, 3), round(slip, 2)])
        out[str(number)] = rows
    return out


def summary_of(errors: np.ndarray, count: int) -> dict[str, Any]:
    """RMS and max of the distances, and each robot's mean along/cross-track offset (a bias) in mm."""
    distance = np.hypot(errors[:, 1], errors[:, 2])
    bias = {
        str(n): [round(1e3 * float(errors[errors[:, 0] == n, k].mean()), 1) for k in (1, 2)]
        for n in range(count)
        if np.any(errors[:, 0] == n)
    }
    series: dict[str, list[list[float]]] = {}
    for n in range(count):  # each robot's offset at 10 Hz: t s, along and cross mm
        rows = errors[errors[:, 0] == n]
        kept = rows[np.unique(np.floor(rows[:, 3] * 10.0), return_index=True)[1]]
        series[str(n)] = [
            [round(float(r[3]), 2), round(1e3 * float(r[1]), 1), round(1e3 * float(r[2]), 1)] for r in kept
        ]
    return {
        "rms_m": float(np.sqrt(np.mean(distance**2))),
        "max_m": float(distance.max()),
        "samples": len(distance),
        "bias_along_cross_mm": bias,
        "series_t_along_cross_mm": series,
    }


def closest(
    watcher: Any, labels: list[Any], t_from: float, t_to: float, obstacle: tuple[float, float]
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The closest two robots and the closest robot to the obstacle's edge, over poses carried to a 20 ms grid
    from `t_from` to `t_to`: each the distance (m), who and when (s after `t_from`)."""
    grid = np.arange(t_from, t_to, 0.02)
    xy = np.full((len(grid), len(labels), 2), np.nan)
    with watcher.lock:
        series = {label: sorted(watcher.poses[label], key=lambda p: p.t) for label in labels}
    for n, label in enumerate(labels):
        t = np.array([p.t for p in series[label]])
        xs, ys = np.array([p.x for p in series[label]]), np.array([p.y for p in series[label]])
        xy[:, n, 0], xy[:, n, 1] = np.interp(grid, t, xs), np.interp(grid, t, ys)
    gaps = np.linalg.norm(xy[:, :, None] - xy[:, None], axis=-1)
    gaps[:, np.arange(len(labels)), np.arange(len(labels))] = np.inf
    to_obstacle = np.hypot(xy[:, :, 0] - obstacle[0], xy[:, :, 1] - obstacle[1]) - OBSTACLE_RADIUS_M
    k, i, j = np.unravel_index(int(np.nanargmin(gaps)), gaps.shape)
    m, r = np.unravel_index(int(np.nanargmin(to_obstacle)), to_obstacle.shape)
    pair = {
        "m": float(gaps[k, i, j]),
        "robots": [str(labels[i]), str(labels[j])],
        "at_s": round(float(grid[k] - t_from), 2),
    }
    edge = {"m": float(to_obstacle[m, r]), "robot": str(labels[r]), "at_s": round(float(grid[m] - t_from), 2)}
    edge["series_s_m"] = [
        [round(float(grid[k] - t_from), 2), round(float(to_obstacle[k, r]), 3)] for k in range(0, len(grid), 5)
    ]
    return pair, edge


def wait_mission(watcher: Any, keys_label: Any, timeout_s: float) -> float:
    """The fleet's start (the leader's mission t0), waiting as long as the vehicles take to arm."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with watcher.lock:
            statuses = watcher.statuses.get(keys_label, [])
            running = [s for s in statuses if s.state == "running"]
        if running:
            return running[0].t
        time.sleep(0.2)
    raise RuntimeError(f"the fleet did not start within {timeout_s:.0f} s")


def fleet_run(
    binary: Path | None,
    workdir: Path,
    bridge: dict[str, Any],
    kind: str,
    safety: dict[str, Any],
    sitl: dict[str, Any] | None = None,
    gains: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The run above on ArduRover (`binary`), or with `kind` "sitl" / "sim" on the project's own vehicles."""
    config_path = write_config(workdir, fleet_table(bridge, kind, safety, sitl, gains))
    config = load_config(config_path)
    labels = config.robot_labels()
    keys = Keys(config.fleet.name)
    rovers = [] if binary is None else start_rovers(binary, config, workdir)
    try:
        launched_s = time.time()
        with launched(config_path, "--duration", str(END_S + 5.0), log_dir=workdir / "logs"):
            with watching(config_path) as watcher, open_session(config.zenoh, wait_s=30.0) as session:
                heard: list[float] = []  # when the obstacle's puts came: it binds from the first to the last + keep
                session.declare_subscriber(keys.obstacle("rock"), lambda sample: heard.append(time.time()))
                t0 = wait_mission(watcher, LEADER, 150.0)
                arming_s = t0 - launched_s
                time.sleep(max(0.0, t0 + CHANGE_AT_S - 1.0 - time.time()))
                session.put(keys.formation(1), formation(1, t0 + CHANGE_AT_S, CHANGE_S, phi=0.6, beta=1.5))
                time.sleep(max(0.0, t0 + SAFETY_AT_S - 0.5 - time.time()))
                leader, _ = watcher.latest(LEADER)
                assert leader is not None
                ahead = 5.0 / RADIUS_M  # 5 m ahead on the leader's circle (turning left)
                cx, cy = leader.x - RADIUS_M * math.sin(leader.theta), leader.y + RADIUS_M * math.cos(leader.theta)
                ox, oy = cx + RADIUS_M * math.sin(leader.theta + ahead), cy - RADIUS_M * math.cos(leader.theta + ahead)
                obstacle = subprocess.Popen(
                    fleet_cmd("obstacle", str(config_path), "--id", "rock", "--x", f"{ox:.3f}", "--y", f"{oy:.3f}",
                              "--radius", str(OBSTACLE_RADIUS_M), "--duration", str(SAFETY_S)),
                    cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT,
                )  # fmt: skip
                session.put(keys.formation(1), formation(1, time.time() + 0.3, 2.0, phi=0.6, beta=0.2))
                time.sleep(SAFETY_S)
                session.put(keys.formation(1), formation(1, time.time() + 0.2, 2.0, phi=0.6, beta=1.5))
                terminate(obstacle, 20.0)
                time.sleep(max(0.0, t0 + END_S - time.time()))
                circle = errors_in(watcher, labels, t0, CIRCLE_S)
                change = errors_in(watcher, labels, t0, CHANGE_WINDOW_S)
                slip = slip_in(watcher, labels, t0, (CIRCLE_S[0], CHANGE_WINDOW_S[1]))
                window = (t0 + SAFETY_AT_S - 1.0, t0 + SAFETY_AT_S + SAFETY_S + 3.0)
                pair, _ = closest(watcher, labels, *window, (ox, oy))
                assert heard, "the obstacle was never heard"
                _, edge = closest(watcher, labels, heard[0], heard[-1] + OBSTACLE_KEEP_S, (ox, oy))
                edge["in_force_s"] = [round(heard[0] - t0, 2), round(heard[-1] + OBSTACLE_KEEP_S - t0, 2)]
                with watcher.lock:
                    held = sum(1 for s in watcher.statuses.values() for st in s if st.safety_active)
                    modes = sorted({st.mode for s in watcher.statuses.values() for st in s if st.t > t0})
    finally:
        for rover in rovers:
            rover.terminate()
        for rover in rovers:
            try:
                rover.wait(timeout=10)
            except subprocess.TimeoutExpired:
                rover.kill()
    return {
        "arming_s": arming_s,
        "circle": summary_of(circle, len(labels)),
        "change": summary_of(change, len(labels)),
        "slip_t_v_omega_deg": slip,
        "closest_pair_m": pair["m"],
        "closest_to_obstacle_edge_m": edge["m"],
        "closest_pair": pair,
        "closest_to_obstacle": edge,
        "statuses_held_by_safety": held,
        "modes": modes,
    }


RESPONSE_PLAN = [
    (4.0, 0.0, 0.0),
    (10.0, 0.8, 0.0533),
    (6.0, 1.0, 0.0533),
    (6.0, 1.0, 0.3),
    (6.0, 0.5, -0.2),
    (3.0, 0.0, 0.0),
]
"""(duration s, v m/s, ω rad/s) held in turn: the circle's own (0.8, 0.8/15), then steps of each."""
SINES = [(8.0, "v", 0.5), (8.0, "w", 0.5), (8.0, "v", 1.0), (8.0, "w", 1.0)]
"""(duration s, channel, frequency Hz) after the steps: the circle's (v, ω) with 0.3 of a sine on one channel."""
SINE_AMPLITUDE = 0.3
FIT_STEP_S = 0.01


def response_run(binary: Path, workdir: Path) -> dict[str, Any]:
    """One instance driven through `RESPONSE_PLAN` by the bridge at 20 Hz; what it did, from its telemetry."""
    from bridges.mavlink.bridge import MavlinkBridge
    from bridges.mavlink.frames import Datum

    config_path = write_config(workdir, fleet_table({}))
    config = load_config(config_path)
    rover = start_rovers(binary, config, workdir, count=1)[0]
    bridge = MavlinkBridge("tcp:127.0.0.1:5760", 1, config.bridge, Datum(*config.fleet.datum), clock=time.time)
    try:
        booted_s = time.time()
        bridge.start()
        arming_s = time.time() - booted_s
        poses: list[tuple[float, float, float]] = []
        sent: list[tuple[float, float, float]] = []
        t0 = time.time()

        def hold(until_s: float, command: Any) -> None:
            while (now := time.time()) < until_s:
                v_mps, omega_radps = command(now)
                bridge.send(v_mps, omega_radps)
                sent.append((now - t0, v_mps, omega_radps))
                pose = bridge.latest_pose()
                if pose is not None and (not poses or pose.t_s - t0 > poses[-1][0]):
                    poses.append((pose.t_s - t0, pose.v_mps, pose.omega_radps))
                time.sleep(0.05)

        for duration_s, v_mps, omega_radps in RESPONSE_PLAN:
            hold(time.time() + duration_s, lambda now, v=v_mps, w=omega_radps: (v, w))
        steps = step_figures(np.array(poses))
        circle = RESPONSE_PLAN[1][1:]
        for duration_s, channel, hz in SINES:
            began = time.time()

            def sine(now: float, channel: str = channel, hz: float = hz, began: float = began) -> tuple[float, float]:
                wave = SINE_AMPLITUDE * math.sin(2.0 * math.pi * hz * (now - began))
                return (circle[0] + wave, circle[1]) if channel == "v" else (circle[0], circle[1] + wave)

            hold(began + duration_s, sine)
        bridge.stop()
    finally:
        rover.terminate()
        rover.wait(timeout=10)
    fit = fit_response(np.array(sent), np.array(poses), start_s=RESPONSE_PLAN[0][0])
    return {"arming_s": arming_s, **steps, "fit": fit}


def fit_response(sent: np.ndarray, poses: np.ndarray, start_s: float) -> dict[str, Any]:
    """The dead time and first-order lag per channel that best turn the commands sent (t, v, ω) into the speeds
    the vehicle reported (t, v, ω; both stamped on this machine's clock, so the dead time includes the
    telemetry's way back): least squares over a grid, from `start_s` on. What `[bridge] lead_s`,
    `speed_lag_s` and `turn_lag_s` take (one dead time for both: the larger channel's weighs most)."""
    grid = np.arange(sent[0, 0], sent[-1, 0], FIT_STEP_S)
    held = {k: sent[np.clip(np.searchsorted(sent[:, 0], grid, side="right") - 1, 0, None), k] for k in (1, 2)}
    keep = poses[:, 0] >= start_s
    out: dict[str, Any] = {}
    for name, k in (("speed", 1), ("turn", 2)):
        best: tuple[float, float, float] | None = None
        for dead_s in np.arange(0.0, 0.31, 0.01):
            shifted = np.interp(grid - dead_s, grid, held[k], left=0.0)
            for lag_s in np.arange(0.0, 0.41, 0.01):
                response = shifted.copy()
                if lag_s > 0.0:
                    blend = 1.0 - math.exp(-FIT_STEP_S / lag_s)
                    for j in range(1, len(response)):  # a first-order lag, step by step
                        response[j] = response[j - 1] + (shifted[j] - response[j - 1]) * blend
                model = np.interp(poses[keep, 0], grid, response)
                rms = float(np.sqrt(np.mean((model - poses[keep, k]) ** 2)))
                if best is None or rms < best[2]:
                    best = (float(dead_s), float(lag_s), rms)
        assert best is not None
        out[name] = {"dead_time_s": round(best[0], 3), "lag_s": round(best[1], 3), "rms": round(best[2], 4)}
    return out


def step_figures(poses: np.ndarray) -> dict[str, Any]:
    """Steady speed and turn rate over the last 3 s of each step, and the times to 10/63/90 % of each step."""
    t, v, omega = poses.T
    out: dict[str, Any] = {"steady": [], "steps": []}
    start = 0.0
    previous: tuple[float, float] | None = None
    for duration_s, v_cmd, w_cmd in RESPONSE_PLAN:
        tail = (t >= start + duration_s - 3.0) & (t < start + duration_s)
        out["steady"].append(
            {"v_cmd": v_cmd, "v": float(v[tail].mean()), "w_cmd": w_cmd, "w": float(omega[tail].mean())}
        )
        if previous is not None:
            for name, series, before, after in (("v", v, previous[0], v_cmd), ("w", omega, previous[1], w_cmd)):
                if abs(after - before) < 0.1:
                    continue
                span = (t >= start) & (t < start + 3.0)
                fraction = (series[span] - before) / (after - before)
                times = {}
                for level in (0.1, 0.63, 0.9):
                    reached = np.nonzero(fraction >= level)[0]
                    times[f"t{round(level * 100)}_s"] = float(t[span][reached[0]] - start) if len(reached) else None
                out["steps"].append({"of": name, "from": before, "to": after, **times})
        previous = (v_cmd, w_cmd)
        start += duration_s
    return out


def _value(text: str) -> float | str:
    """A KEY=VALUE setting's value: a number where it reads as one (`trim_s=5`), else the word (`steer_by=course`)."""
    try:
        return float(text)
    except ValueError:
        return text


def inside(args: argparse.Namespace) -> None:
    subprocess.run(["ip", "link", "set", "lo", "up"], check=True)
    # Three agents, not a hundred: each keeps its session group at the machine's share (fleet.ops.process
    # lowers it to 15 by default, which on a shared machine starves a 20 Hz loop behind other sessions).
    os.environ.setdefault("FLEET_SESSION_NICE", "0")
    binary = Path(args.ardurover).resolve() if args.kind == "mavlink" else None
    name = "ardurover-response" if args.response else "ardurover" if binary is not None else f"ardurover-{args.kind}"
    name = args.results or name
    run = benchlib.Run(name)
    workdir = Path(tempfile.mkdtemp(prefix="ardurover-"))
    print(f"logs and the instances' files in {workdir}", flush=True)
    if args.response:
        assert binary is not None, "--response drives ArduRover"
        row: dict[str, Any] = response_run(binary, workdir)
        summary = f"armed in {row['arming_s']:.1f} s; steps {row['steps']}; fitted {row['fit']}"
    else:
        bridge = dict(item.split("=", 1) for item in args.bridge)
        settings = {k: _value(v) for k, v in bridge.items()}
        safety = {k: float(v) for k, v in (item.split("=", 1) for item in args.safety)}
        sitl = {k: _value(v) for k, v in (item.split("=", 1) for item in args.sitl)}
        gains = {k: float(v) for k, v in (item.split("=", 1) for item in args.gains)}
        row = {"kind": args.kind, "bridge": bridge, "safety": safety, "sitl": sitl, "gains": gains}
        row.update(fleet_run(binary, workdir, settings, args.kind, safety, sitl, gains))
        circle, change = row["circle"], row["change"]
        summary = (
            f"fleet started {row['arming_s']:.1f} s after launch; circle {1e3 * circle['rms_m']:.1f} mm RMS "
            f"({1e3 * circle['max_m']:.1f} max; along/cross bias mm {circle['bias_along_cross_mm']}); change "
            f"{1e3 * change['rms_m']:.1f} mm RMS ({1e3 * change['max_m']:.1f} max); closest pair "
            f"{row['closest_pair_m']:.3f} m {row['closest_pair']}, obstacle edge "
            f"{row['closest_to_obstacle_edge_m']:.3f} m by {row['closest_to_obstacle']['robot']} "
            f"at {row['closest_to_obstacle']['at_s']} s; "
            f"modes {row['modes']}"
        )
    run.finish(row, summary)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--ardurover", default=os.environ.get("ARDUROVER"), help="path of build/sitl/bin/ardurover")
    parser.add_argument("--response", action="store_true", help="measure one vehicle's response instead")
    parser.add_argument("--bridge", action="append", default=[], metavar="KEY=VALUE", help="[bridge] setting")
    parser.add_argument("--safety", action="append", default=[], metavar="KEY=VALUE", help="[safety] setting")
    parser.add_argument(
        "--sitl", action="append", default=[], metavar="KEY=VALUE", help="[sitl] setting (with --kind sitl)"
    )
    parser.add_argument(
        "--kind",
        choices=["mavlink", "sitl", "sim"],
        default="mavlink",
        help="sitl / sim: the same run without ArduRover",
    )
    parser.add_argument("--gains", action="append", default=[], metavar="KEY=VALUE", help="[gains] setting")
    parser.add_argument("--results", help="the results' name in bench/results (default: ardurover[-KIND])")
    parser.add_argument("--inside", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.kind == "mavlink" and (not args.ardurover or not Path(args.ardurover).is_file()):
        sys.exit(
            "bench/ardurover.py needs ArduPilot's Rover SITL binary: --ardurover PATH/build/sitl/bin/ardurover "
            "(or $ARDUROVER); docs/ardurover.md says how to build it"
        )
    if args.inside:
        inside(args)
        return
    if shutil.which("ip") is None or os.geteuid() != 0:
        sys.exit("bench/ardurover.py needs root and iproute2 (`ip netns`) for its network namespace")
    namespace = f"ardurover-{uuid.uuid4().hex[:6]}"
    subprocess.run(["ip", "netns", "add", namespace], check=True)
    try:
        command = ["ip", "netns", "exec", namespace, sys.executable, __file__, "--inside", *sys.argv[1:]]
        sys.exit(subprocess.run(command, cwd=REPO).returncode)
    finally:
        subprocess.run(["ip", "netns", "del", namespace], check=False)


if __name__ == "__main__":
    main()
