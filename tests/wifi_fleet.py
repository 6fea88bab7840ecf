"""A fleet on loopback in which one robot reaches its router through the link emulator.

Shared by tests/integration/test_wifi_links.py and bench/links.py: a router, one `fleet host`
process with every other robot, and `fleet agent CONFIG --robot L/I/J --site wifi` whose
`[zenoh.sites.wifi] connect` is the emulator's port; a watching client of the test's own.
Every process is stopped on exit, and none is left.
"""

from __future__ import annotations

import subprocess
import time
import tomllib
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path
from typing import Any

import tomli_w
import zenoh
from fleet_harness import (
    REPO,
    Watcher,
    assert_no_processes,
    fleet_cmd,
    listening,
    slot_distance,
    terminate,
    write_config,
)
from link_emulator import LinkEmulator, LinkProfile

from fleet.config import FleetConfig, load_config
from fleet.contract.keys import Keys
from fleet.core.hierarchy import Label
from fleet.runtime.zenoh_session import open_session

SITE = "wifi"


@dataclass
class WifiFleet:
    config_path: Path
    config: FleetConfig
    robot: Label
    """The robot behind the emulated link."""
    emulator: LinkEmulator
    watcher: Watcher
    session: zenoh.Session
    agent_log: Path

    def alive(self, label: Label, timeout_s: float = 1.0) -> bool:
        """Whether the router knows the robot's liveliness token now."""
        key = Keys(self.config.fleet.name).alive(label)
        replies = self.session.liveliness().get(key, timeout=timeout_s)
        return any(reply.ok is not None for reply in replies)

    def slot_errors(self, since_s: float, until_s: float, label: Label | None = None) -> list[float]:
        """A robot's (default: the emulated one's) distance from its slot at each of its poses stamped
        in [since, until] (wall clock), each paired with its own newest reference no later than the pose."""
        label = self.robot if label is None else label
        with self.watcher.lock:
            poses = list(self.watcher.poses.get(label, []))
            references = sorted(self.watcher.references.get(label, []), key=lambda r: r.t)
        errors, k = [], 0
        for pose in sorted((p for p in poses if since_s <= p.t <= until_s), key=lambda p: p.t):
            while k + 1 < len(references) and references[k + 1].t <= pose.t:
                k += 1
            if references and references[k].t <= pose.t and pose.t - references[k].t < 0.1:
                errors.append(slot_distance(pose, references[k]))
        return errors

    def state_fraction(self, state: str, since_s: float, until_s: float, label: Label | None = None) -> float:
        """The fraction of a robot's (default: the emulated one's) statuses stamped in [since, until]
        that say `state` (`stale`, `no-time`): statuses come at 2 Hz, so over a long window this is
        the time it spent so."""
        label = self.robot if label is None else label
        with self.watcher.lock:
            states = [s.state for s in self.watcher.statuses.get(label, []) if since_s <= s.t <= until_s]
        return sum(s == state for s in states) / len(states) if states else 0.0

    def clock_uncertainties_s(self, since_s: float, until_s: float, label: Label | None = None) -> list[float]:
        """The fleet-time bounds a robot's (default: the emulated one's) statuses in [since, until] state."""
        label = self.robot if label is None else label
        with self.watcher.lock:
            return [s.clock_uncertainty_s for s in self.watcher.statuses.get(label, []) if since_s <= s.t <= until_s]

    def missing_fraction(self, since_s: float, until_s: float, label: Label | None = None) -> float:
        """The fraction of a robot's control periods in [since, until] without a virtual leader of
        its own heard: an agent publishes one every period it has a fresh reference, none while stale
        or without fleet time, and none for a period its loop missed (a loaded machine). Counted in
        the gaps between its references longer than two periods, not by the number of references: a
        follower woken by each arrival steps more often than its rate when arrivals jitter (a step at
        least every 1.25 periods; up to 1.1 times its rate over time, `fleet.runtime.pacing`), and
        those extra steps must not hide the periods without one. Ask only for a window whose
        references had time to arrive."""
        label = self.robot if label is None else label
        period_s = 1.0 / self.config.fleet.rate_hz
        with self.watcher.lock:
            stamps = sorted(r.t for r in self.watcher.references.get(label, []) if since_s <= r.t <= until_s)
        edges = [since_s, *stamps, until_s]
        gaps_s = [b - a for a, b in pairwise(edges)]
        missing = sum(gap_s / period_s - 1.0 for gap_s in gaps_s if gap_s > 2.0 * period_s)
        return missing * period_s / (until_s - since_s) if until_s > since_s else 0.0


def _start(args: list[str], log: Path) -> subprocess.Popen[bytes]:
    with log.open("wb") as out:
        return subprocess.Popen(fleet_cmd(*args), cwd=REPO, stdout=out, stderr=subprocess.STDOUT)


@contextmanager
def wifi_fleet(
    directory: Path,
    robot: Label,
    profile: LinkProfile,
    seed: int = 0,
    max_duration_s: float = 300.0,
    **overrides: Any,
) -> Iterator[WifiFleet]:
    """Example 1 (followers on their slots from the start unless `overrides` say otherwise) with
    `robot` behind an emulated link of `profile`; yields once every robot was heard."""
    config_path = write_config(directory, **{"sim": {"start_error": [0.0, 0.0, 0.0]}, **overrides})
    data = tomllib.loads(config_path.read_text())
    router_port = int(data["zenoh"]["router"].rsplit(":", 1)[1])
    logs = directory / "logs"
    logs.mkdir(exist_ok=True)
    processes: list[subprocess.Popen[bytes]] = []
    with ExitStack() as stack:
        emulator = stack.enter_context(LinkEmulator(router_port, profile, seed=seed, max_duration_s=max_duration_s))
        data["zenoh"]["sites"] = {SITE: {"connect": [emulator.endpoint]}}
        config_path.write_text(tomli_w.dumps(data))
        config = load_config(config_path)
        try:
            processes.append(_start(["router", str(config_path)], logs / "router.log"))
            deadline = time.monotonic() + 20.0
            while not listening(router_port) and time.monotonic() < deadline:
                time.sleep(0.1)
            others = ",".join(str(label) for label in config.robot_labels() if label != robot)
            processes.append(_start(["host", str(config_path), "--robots", others], logs / "host.log"))
            agent_log = logs / "agent.log"
            processes.append(_start(["agent", str(config_path), "--robot", str(robot), "--site", SITE], agent_log))
            session = stack.enter_context(open_session(config.zenoh, wait_s=20.0))
            watcher = Watcher(config)
            session.declare_subscriber(f"fleet/{config.fleet.name}/**", watcher.on_sample)
            fleet = WifiFleet(config_path, config, robot, emulator, watcher, session, agent_log)
            labels = config.robot_labels()
            watcher.wait_for(lambda: all(all(watcher.latest(label)) for label in labels), 60, "every robot")
            yield fleet
        except BaseException:
            for log in sorted(logs.glob("*.log")):
                print(f"--- {log.name}\n" + "\n".join(log.read_text(errors="replace").splitlines()[-10:]))
            raise
        finally:
            for process in reversed(processes):
                terminate(process, 20.0)
    assert_no_processes(str(config_path))
