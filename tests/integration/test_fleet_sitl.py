"""Example 1 on SITL rovers: every agent drives its own `fleet sitl` rover over MAVLink.

With kind "sitl" `fleet launch` starts the rovers itself; with kind "mavlink" the agents reach
rovers someone else started (`fleet sitl CONFIG`), exactly as they would reach real ones.
"""

from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path

import pytest
from fleet_harness import (
    REPO,
    Watcher,
    assert_no_processes,
    fleet_cmd,
    free_tcp_port,
    launched,
    listening,
    processes_mentioning,
    run_fleet,
    slot_distance,
    terminate,
    watching,
    write_config,
)

from fleet.config import FleetConfig, load_config
from fleet.core.hierarchy import Label

pytestmark = pytest.mark.integration

SETTLE_S = 20.0
# Measured on a 2-core machine (sitl defaults: 2 m/s² accel limit, 0.15 s time constant, 25 Hz
# telemetry, 50 Hz control): followers start 0.58–0.60 m off their slots; the worst robot is
# 0.018 m off 5 s after every reference is up and 0.003–0.010 m from 10 s to 35 s, with both
# kind "sitl" and kind "mavlink"; at load 17, 0.016-0.023 m from 5 s to 20 s. The bound is twice
# that loaded worst and a twelfth of the start error: a robot that settles a few centimetres off
# fails. The ideal `sim` run settles below 1 mm.
SETTLED_M = 0.05
FAST_SITL = {"ekf_ready_s": 1.0}
"""The rovers' EKF uses GPS 1 s after start (ArduRover's 40 s default would eat the test's time);
the bridges still meet the refused GUIDED and arming of the start-up."""


def require_sitl() -> None:
    result = run_fleet("sitl", "--help", timeout_s=30)
    assert result.returncode == 0, (
        f"`fleet sitl` is missing (the SITL rover, sim/sitl.py): {result.stderr.strip()[-300:]}"
    )


def run_and_measure(
    config_path: Path, config: FleetConfig, tmp_path: Path
) -> tuple[list[float], dict[Label, float], Watcher]:
    """Launch the fleet, wait until every robot has held within SETTLED_M of its slot for 3 s (at most
    SETTLE_S): the robots' start errors and their worst over that hold. The test stops it once settled
    (`--duration` ending a launch with status 0 is test_fleet_launch's)."""
    labels = config.robot_labels()
    with launched(config_path, log_dir=tmp_path / "logs"):
        with watching(config_path) as watcher:
            watcher.wait_for(lambda: all(watcher.latest(label)[0] for label in labels), 60, "a pose from every robot")
            watcher.wait_for(
                lambda: all(watcher.latest(label)[1] for label in labels), 30, "a reference from every robot"
            )
            start_errors = [slot_distance(*watcher.latest(label)) for label in labels[1:]]  # type: ignore[arg-type]
            processes = processes_mentioning(str(config_path))
            settling = time.monotonic()
            errors = watcher.wait_settled(labels, SETTLED_M, SETTLE_S, hold_s=3.0)
            settled_s = time.monotonic() - settling
            statuses = {label: watcher.statuses[label][-1] for label in labels}
    assert all(s.bridge == "ok" and s.mode == "GUIDED" and s.armed for s in statuses.values()), statuses
    agents = {pid for pid, cmd in processes if " agent " in cmd}
    assert len(agents) == len(labels), f"one agent process per robot: {processes}"
    print(
        f"start errors {max(start_errors):.2f} m; settled {settled_s:.1f} s after every reference, worst over 3 s: "
        + ", ".join(f"{k} {v:.3f}" for k, v in errors.items())
    )
    return start_errors, errors, watcher


def test_example1_converges_on_sitl_rovers_started_by_launch(tmp_path: Path) -> None:
    require_sitl()
    config_path = write_config(tmp_path, bridge={"kind": "sitl", "base_port": free_tcp_port(9)}, sitl=FAST_SITL)
    config = load_config(config_path)
    labels = config.robot_labels()
    seen: list[tuple[int, str]] = []

    def rovers() -> list[tuple[int, str]]:
        found = [(pid, cmd) for pid, cmd in processes_mentioning(str(config_path)) if " sitl " in cmd]
        if len(found) > len(seen):
            seen[:] = found
        return found

    start_errors, errors, _ = run_and_measure_with(config_path, config, tmp_path, rovers)
    assert len({pid for pid, _ in seen}) == len(labels), f"one SITL rover process per robot: {seen}"
    assert min(start_errors) > 0.3, f"followers should start off their slots: {start_errors}"
    assert max(errors.values()) < SETTLED_M, f"formation error on SITL: {errors}"
    assert_no_processes(str(config_path))


def run_and_measure_with(config_path: Path, config: FleetConfig, tmp_path: Path, probe):  # type: ignore[no-untyped-def]
    import threading

    stop = threading.Event()

    def watch() -> None:
        while not stop.is_set():
            probe()
            stop.wait(1.0)

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    try:
        return run_and_measure(config_path, config, tmp_path)
    finally:
        stop.set()
        thread.join(5)


def test_example1_converges_over_mavlink_on_rovers_started_apart(tmp_path: Path) -> None:
    require_sitl()
    config_path = write_config(tmp_path, bridge={"kind": "mavlink", "base_port": free_tcp_port(9)}, sitl=FAST_SITL)
    config = load_config(config_path)
    # The rovers read a copy of the config, so that `launched` (which checks that nothing started
    # with the fleet's config outlives it) tells the rovers, which must outlive it, from the fleet.
    rovers_config = tmp_path / "rovers" / config_path.name
    rovers_config.parent.mkdir()
    rovers_config.write_text(config_path.read_text())
    sitl_log = (tmp_path / "sitl.log").open("wb")
    rovers = subprocess.Popen(
        fleet_cmd("sitl", str(rovers_config), "--log-dir", str(tmp_path / "sitl-logs")),
        cwd=REPO,
        stdout=sitl_log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 30.0
        for number in range(len(config.robot_labels())):
            while not listening(config.bridge.port_for(number)):
                assert rovers.poll() is None, f"`fleet sitl` exited: {(tmp_path / 'sitl.log').read_text()[-2000:]}"
                assert time.monotonic() < deadline, f"rover {number} not listening after 30 s"
                time.sleep(0.1)
        _, errors, _ = run_and_measure(config_path, config, tmp_path)
        assert rovers.poll() is None, "the rovers must outlive the fleet that drove them"
    finally:
        terminate(rovers, 20.0)
        sitl_log.close()
    assert max(errors.values()) < SETTLED_M, f"formation error over MAVLink: {errors}"
    assert_no_processes(str(rovers_config))


def test_a_rover_that_goes_silent_mid_run_is_reported_and_rejoins(tmp_path: Path) -> None:
    """SIGSTOP one robot's rover while the fleet runs: its agent keeps running, reports the bridge
    lost, and once the rover continues the bridge reconnects and the robot returns to its slot."""
    require_sitl()
    config_path = write_config(
        tmp_path, bridge={"kind": "sitl", "base_port": free_tcp_port(9), "silent_after_s": 1.5}, sitl=FAST_SITL
    )
    config = load_config(config_path)
    labels = config.robot_labels()
    victim = Label(2, 1, 1)
    with launched(config_path, "--duration", "45", log_dir=tmp_path / "logs") as launcher:
        with watching(config_path) as watcher:
            watcher.wait_for(
                lambda: all(watcher.latest(label)[1] for label in labels), 60, "a reference from every robot"
            )
            time.sleep(5.0)
            rover = [
                pid for pid, cmd in processes_mentioning(str(config_path)) if " sitl " in cmd and str(victim) in cmd
            ]
            assert len(rover) == 1, rover
            import os

            os.kill(rover[0], signal.SIGSTOP)
            stopped = time.monotonic()
            try:
                watcher.wait_for(
                    lambda: watcher.statuses[victim][-1].bridge == "lost",
                    6.0,
                    f"{victim}'s agent to report its bridge lost",
                )
                lost_s = time.monotonic() - stopped
                time.sleep(2.0)
                agents_alive = all(watcher.statuses[label][-1].t > time.time() - 2.0 for label in labels)
            finally:
                os.kill(rover[0], signal.SIGCONT)
            resumed = time.monotonic()
            watcher.wait_for(
                lambda: watcher.statuses[victim][-1].bridge == "ok", 20.0, f"{victim}'s bridge to reconnect"
            )
            back_s = time.monotonic() - resumed

            def error_m() -> float:
                return slot_distance(*watcher.latest(victim))  # type: ignore[arg-type]

            try:
                watcher.wait_for(lambda: error_m() < SETTLED_M, 20.0, f"{victim} back within {SETTLED_M} m of its slot")
            finally:
                settled_s = time.monotonic() - resumed
            time.sleep(2.0)  # and stays there
            error = error_m()
        assert terminate(launcher, 30.0) == 0  # the rest of --duration would prove nothing more
    assert agents_alive, "every agent keeps publishing its status while one rover is silent"
    print(
        f"{victim}: bridge lost {lost_s:.1f} s after SIGSTOP, ok {back_s:.1f} s after SIGCONT, "
        f"within {SETTLED_M} m of its slot {settled_s:.1f} s after it, {error:.3f} m 2 s later"
    )
    assert error < SETTLED_M, f"{victim} did not stay in its slot: {error:.3f} m"
