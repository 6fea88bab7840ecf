"""`fleet launch` heals its fleet: a killed agent, a frozen one, the router, the leader and the recorder
come back, and a launcher SIGKILLed while it restarts one leaves nothing behind (a short bench/chaos.py)."""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path

import pytest
from fleet_harness import (
    REPO,
    assert_no_processes,
    fleet_cmd,
    launched,
    listening,
    processes_mentioning,
    robot_pids,
    slot_distance,
    terminate,
    watching,
    write_config,
)

from fleet.config import load_config
from fleet.contract.keys import Keys
from fleet.core.hierarchy import LEADER, Label
from fleet.runtime.liveliness import LivelinessWatcher
from fleet.runtime.zenoh_session import open_session

pytestmark = pytest.mark.integration

SUB_LEADER = Label(1, 0, 1)
CHILDREN = [Label(2, 1, 1), Label(2, 1, 2), Label(2, 1, 3)]
FROZEN = Label(2, 2, 2)
FIRST_BACKOFF_S = 1.0


class Tokens:
    """When each robot's token came (the test's own zenoh client)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.came: dict[Label, list[float]] = {}

    def on_change(self, label: Label, alive: bool) -> None:
        if alive:
            with self.lock:
                self.came.setdefault(label, []).append(time.time())

    def back_after(self, label: Label, t_s: float) -> float | None:
        with self.lock:
            return next((t for t in self.came.get(label, []) if t > t_s), None)


def _pid(config_path: Path, label: Label) -> int:
    pid = robot_pids(config_path).get(str(label))
    assert pid is not None, f"no process for {label}"
    return pid


def test_the_launcher_restarts_what_dies_and_nothing_outlives_it(tmp_path: Path) -> None:
    config_path = write_config(tmp_path, sim={"start_error": [0.0, 0.0, 0.0]})
    config = load_config(config_path)
    labels = config.robot_labels()
    record = tmp_path / "run.mcap"
    tokens = Tokens()
    with (
        launched(config_path, "--duration", "120", "--record", str(record), log_dir=tmp_path / "logs") as launcher,
        watching(config_path) as w,
        open_session(config.zenoh) as session,
    ):
        LivelinessWatcher(session, Keys(config.fleet.name), on_change=tokens.on_change)
        w.wait_settled(labels, 0.05, 60.0, hold_s=2.0)

        # 1. A sub-leader SIGKILLed: back after its backoff, on its slot, its children on it again.
        killed_at = time.time()
        os.kill(_pid(config_path, SUB_LEADER), signal.SIGKILL)
        w.wait_for(lambda: tokens.back_after(SUB_LEADER, killed_at) is not None, FIRST_BACKOFF_S + 5.0, "its token")
        back_at = tokens.back_after(SUB_LEADER, killed_at)
        assert back_at is not None
        print(f"\nmeasured: token back {back_at - killed_at:.2f} s after the kill (backoff {FIRST_BACKOFF_S:g} s)")

        def on_slot(label: Label, since_s: float) -> bool:
            """Its newest pose, stamped after `since_s`, within 5 cm of its slot."""
            pose, reference = w.latest(label)
            fresh = pose is not None and reference is not None and pose.t > since_s
            return fresh and slot_distance(pose, reference) < 0.05  # type: ignore[arg-type]

        w.wait_for(lambda: on_slot(SUB_LEADER, back_at), 10.0, "the restarted sub-leader on its slot")
        print(f"measured: on its slot {time.time() - back_at:.2f} s after its token")
        w.wait_for(
            lambda: all(
                w.statuses[c][-1].reference_from == str(SUB_LEADER) and w.statuses[c][-1].t > back_at for c in CHILDREN
            ),
            10.0,
            "its children back on it",
        )
        w.wait_for(lambda: w.statuses[SUB_LEADER][-1].restarts == 1, 5.0, "its status counting the restart")

        # 2. A follower frozen for 3 s: not restarted (it did not exit), on its slot again after.
        frozen_pid = _pid(config_path, FROZEN)
        os.kill(frozen_pid, signal.SIGSTOP)
        time.sleep(3.0)
        os.kill(frozen_pid, signal.SIGCONT)
        resumed_at = time.time()
        w.wait_for(lambda: on_slot(FROZEN, resumed_at), 10.0, "the frozen follower on its slot")
        assert _pid(config_path, FROZEN) == frozen_pid

        # 3. The router SIGKILLed: every robot back on its slot within 10 s.
        router = [pid for pid, cmd in processes_mentioning(f"fleet router {config_path}")]
        assert len(router) == 1, router
        cut_at = time.time()
        os.kill(router[0], signal.SIGKILL)
        w.wait_for(lambda: all(on_slot(label, cut_at + 0.5) for label in labels), 10.0, "every robot after the router")
        print(f"measured: every robot on its slot {time.time() - cut_at:.2f} s after the router's kill")

        # 4. The leader SIGKILLed (its path paused a moment ago, for the router): the restarted leader
        # carries on its path from where the last one was, not from its config's start or ahead of it.
        _, before = w.latest(LEADER)
        assert before is not None
        killed_at = time.time()
        os.kill(_pid(config_path, LEADER), signal.SIGKILL)
        w.wait_for(lambda: tokens.back_after(LEADER, killed_at) is not None, FIRST_BACKOFF_S + 5.0, "its token")
        back_at = tokens.back_after(LEADER, killed_at)
        assert back_at is not None
        w.wait_for(lambda: (w.latest(LEADER)[1] or before).t > back_at, 10.0, "the restarted leader's reference")
        with w.lock:
            after = next(r for r in w.references[LEADER] if r.t > back_at)
        jump_m = math.hypot(after.x - before.x, after.y - before.y)
        print(f"measured: the restarted leader's path {jump_m:.3f} m on from its predecessor's last reference")
        assert jump_m < 0.5, f"the path jumped {jump_m:.2f} m over the leader's restart (its pauses and absence lost)"
        w.wait_for(lambda: all(on_slot(label, back_at) for label in labels), 10.0, "every robot after the leader")

        # 5. The recorder SIGKILLed: the next segment.
        recorder = [pid for pid, cmd in processes_mentioning(f"record {config_path}")]
        assert len(recorder) == 1, recorder
        os.kill(recorder[0], signal.SIGKILL)
        segment = tmp_path / "run.1.mcap"
        w.wait_for(lambda: segment.exists() and segment.stat().st_size > 20_000, 15.0, f"{segment.name} growing")

        # 6. The launcher SIGKILLed just as it has started an agent again: nothing is left.
        leaf = CHILDREN[-1]
        old = _pid(config_path, leaf)
        os.kill(old, signal.SIGKILL)
        w.wait_for(lambda: robot_pids(config_path).get(str(leaf), old) != old, 10.0, "the leaf's new process")
        launcher.kill()
        launcher.wait(timeout=10)
        assert_no_processes(str(config_path), within_s=10.0)


def test_an_agent_stopped_on_purpose_exits_0_and_a_bad_config_2(tmp_path: Path) -> None:
    """The exit statuses a supervisor acts on (docs/field.md's unit, `fleet launch`): SIGTERM is a
    stop on purpose, even while waiting for a router (0: not restarted); a bad config 2 (not
    restarted: it would fail again); a failure 1 (restarted)."""
    config_path = write_config(tmp_path)  # no router runs on its port
    agent = subprocess.Popen(fleet_cmd("agent", str(config_path), "--robot", "1/0/1"), cwd=REPO, stderr=subprocess.PIPE)
    try:
        time.sleep(2.0)
        agent.send_signal(signal.SIGTERM)
        assert agent.wait(timeout=15) == 0
    finally:
        if agent.poll() is None:
            agent.kill()
            agent.wait()
        if agent.stderr is not None:
            agent.stderr.close()
    bad = tmp_path / "bad.toml"
    bad.write_text(config_path.read_text().replace("rate_hz = 50.0", "rate_hz = -1.0"))
    run = subprocess.run(fleet_cmd("agent", str(bad), "--robot", "1/0/1"), cwd=REPO, capture_output=True, text=True)
    assert run.returncode == 2, run.stderr
    assert "rate_hz" in run.stderr


def test_under_systemd_the_agent_says_ready_then_pings_its_watchdog_from_its_loop(tmp_path: Path) -> None:
    """As a `Type=notify` service with `WatchdogSec=2` (docs/field.md): READY=1 once it runs,
    WATCHDOG=1 about every second from the control loop, none while the loop is frozen (systemd
    would kill and restart it), STOPPING=1 and status 0 on SIGTERM."""
    config_path = write_config(tmp_path)
    port = int(load_config(config_path).zenoh.router.rsplit(":", 1)[1])
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(tmp_path / "notify"))
    notify.settimeout(0.2)
    env = dict(os.environ, NOTIFY_SOCKET=str(tmp_path / "notify"), WATCHDOG_USEC="2000000")
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL, "cwd": REPO}
    router = subprocess.Popen(fleet_cmd("router", str(config_path)), **quiet)
    agent = None

    def listen(for_s: float) -> list[str]:
        deadline, got = time.monotonic() + for_s, []
        while time.monotonic() < deadline:
            try:
                text = notify.recv(256).decode()
            except TimeoutError:
                continue
            got.append(text)
        return got

    try:
        deadline = time.monotonic() + 20.0
        while not listening(port) and time.monotonic() < deadline:
            time.sleep(0.1)
        args = fleet_cmd("agent", str(config_path), "--robot", "1/0/1")
        agent = subprocess.Popen(args, env=env, **quiet)
        got: list[str] = []
        deadline = time.monotonic() + 30.0
        while not got and time.monotonic() < deadline:
            got = listen(0.5)
        assert got and got[0] == "READY=1\nWATCHDOG=1", f"first notification: {got}"
        pings = listen(3.0)
        assert 2 <= pings.count("WATCHDOG=1") <= 5, pings
        os.kill(agent.pid, signal.SIGSTOP)
        frozen = listen(2.0)
        os.kill(agent.pid, signal.SIGCONT)
        assert frozen == [], f"pings from a frozen loop: {frozen}"
        assert "WATCHDOG=1" in listen(2.0)
        agent.send_signal(signal.SIGTERM)
        assert agent.wait(timeout=15) == 0
        assert "STOPPING=1" in listen(0.5)
    finally:
        if agent is not None:
            terminate(agent, 10.0)
        terminate(router, 10.0)
        notify.close()
    assert_no_processes(str(config_path))
