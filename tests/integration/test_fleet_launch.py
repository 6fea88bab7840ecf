"""Example 1 as separate processes over a real zenoh router, watched by the test's own client."""

from __future__ import annotations

import itertools
import math
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from fleet_harness import Watcher, launched, robot_pids, run_fleet, slot_distance, terminate, watching, write_config
from mcap.reader import make_reader

from fleet.config import load_config
from fleet.contract.keys import Keys
from fleet.contract.wire import Reference, RobotState, decode
from fleet.ops.process import SESSION_NICE
from fleet.runtime.zenoh_session import open_session

pytestmark = pytest.mark.integration

# A formation change on two levels, so that Ḟ and F̈ enter the references while robots move.
SCHEDULE = [
    {"at_s": 8.0, "level": 1, "transform": {"beta": 1.0, "phi": 0.3}, "duration_s": 4.0},
    {"at_s": 10.0, "level": 2, "transform": {"alpha": 1.5, "gamma": 0.3}, "duration_s": 4.0},
]


def test_example1_converges_with_every_robot_in_its_own_process(tmp_path: Path) -> None:
    config_path = write_config(tmp_path)
    config = load_config(config_path)
    labels = config.robot_labels()
    with launched(config_path, "--duration", "60", log_dir=tmp_path / "logs") as launcher:
        with watching(config_path) as watcher:
            watcher.wait_for(
                lambda: all(all(watcher.latest(label)) for label in labels),
                60,
                "a pose and a reference from every robot",
            )
            # Every robot is its own process: nine agents besides the router.
            start_errors = [slot_distance(*watcher.latest(label)) for label in labels[1:]]
            groups = session_group_nices(config_path)
            assert set(groups) == {str(label) for label in labels}, groups
            # The followers start 0.58 m off their slots; the ideal run is within 1 mm after 20 s.
            # Every robot, the leader included, within 5 cm for 3 s on end; raises with every distance if not.
            watcher.wait_settled(labels, 0.05, 35.0)
        # The rest of --duration would prove nothing more (test_sim_and_launch_agree waits it out).
        assert terminate(launcher, 30.0) == 0, "fleet launch stops cleanly on SIGTERM"
    assert min(start_errors) > 0.3, f"followers should start off their slots: {start_errors}"
    # The leaves' scheduling groups go below the router's; those of the robots others build on do not.
    parents = {str(label) for label in labels if config.hierarchy.children(config.hierarchy.by_label(label).number)}
    assert parents == {"0/0/0", "1/0/1", "1/0/2"}, parents
    assert {label: nice for label, nice in groups.items() if label in parents} == dict.fromkeys(parents, 0), groups
    assert {nice for label, nice in groups.items() if label not in parents} == {SESSION_NICE}, groups


def session_group_nices(config_path: Path) -> dict[str, int]:
    """The nice of each robot process's scheduling group (Linux autogroup: "/autogroup-123 nice 15")."""
    assert Path("/proc/self/autogroup").exists(), "this kernel has no autogroup scheduling (CONFIG_SCHED_AUTOGROUP)"
    return {
        label: int(Path(f"/proc/{pid}/autogroup").read_text().split()[-1])
        for label, pid in robot_pids(config_path).items()
    }


def test_a_reference_nobody_heard_reaches_a_subscriber_that_comes_late(tmp_path: Path) -> None:
    """A robot without children, watched by nobody, does not put its reference (zenoh's matching status);
    a subscriber that comes mid-run hears it within a few periods, every period from then on."""
    config_path = write_config(tmp_path)
    config = load_config(config_path)
    hierarchy = config.hierarchy
    leaf = next(r.label for r in reversed(hierarchy.robots) if not hierarchy.children(r.number))
    labels = config.robot_labels()
    keys = Keys(config.fleet.name)
    watcher = Watcher(config)  # statuses only: a subscription to everything would hear every reference
    references: list[tuple[float, Reference]] = []

    def on_reference(sample: zenoh.Sample) -> None:
        references.append((time.monotonic(), decode(Reference, sample.payload.to_bytes())))

    def running() -> bool:
        with watcher.lock:
            latest = [watcher.statuses[label][-1] for label in labels if watcher.statuses.get(label)]
        return len(latest) == len(labels) and all(s.state == RobotState.RUNNING for s in latest)

    with launched(config_path, "--duration", "60", log_dir=tmp_path / "logs") as launcher:
        with open_session(config.zenoh, wait_s=20.0) as session:
            session.declare_subscriber(keys.every("status"), watcher.on_sample)
            watcher.wait_for(running, 60.0, "every robot running")
            time.sleep(1.0)  # past every robot's next status, which reads the matching status too
            subscribed = time.monotonic()
            session.declare_subscriber(keys.reference(leaf), on_reference)
            time.sleep(2.0)
            heard = list(references)
        assert terminate(launcher, 30.0) == 0, "fleet launch stops cleanly on SIGTERM"
    assert heard, f"no reference of {leaf} in 2 s after subscribing"
    first_s = heard[0][0] - subscribed
    assert first_s < 0.3, f"the first reference of {leaf} came {first_s:.2f} s after subscribing"
    period_s = config.period_s
    gaps = [b.t - a.t for (_, a), (_, b) in itertools.pairwise(heard)]
    assert len(heard) >= 0.5 * (2.0 - first_s) / period_s, f"{len(heard)} references in 2 s: {gaps}"
    assert max(gaps) < 5 * period_s, f"references of {leaf} stopped coming: gaps {gaps}"


def test_three_levels_track_a_scheduled_change_at_two_levels(tmp_path: Path) -> None:
    base = {
        "fleet": {"name": "x", "rate_hz": 50.0, "start_timeout_s": 30.0},
        "leader": {"path": "line", "speed_mps": 0.8, "start": [0.0, 0.0, 0.0], "ramp_s": 2.0},
        "gains": {"kx": 1.5, "ky": 1.0, "ktheta": 1.5},
        "levels": [
            {"children": 2, "offsets": [[-2.0, 3.0], [-2.0, -3.0]], "transform": {"alpha": 1.0, "beta": 1.5}},
            {"children": 2, "offsets": [[-1.5, 1.0], [-1.5, -1.0]], "transform": {"phi": 0.2}},
            {"children": 1, "offsets": [[-1.5, 0.0]]},
        ],
        "schedule": SCHEDULE,
        "sim": {"start_error": [0.0, 0.0, 0.0]},
    }
    config_path = write_config(tmp_path, base)
    config = load_config(config_path)
    labels = config.robot_labels()
    assert len(labels) == 1 + 2 + 4 + 4
    record = tmp_path / "run.mcap"
    with launched(config_path, "--duration", "20", "--record", str(record), log_dir=tmp_path / "logs") as launcher:
        with watching(config_path) as watcher:
            watcher.wait_for(
                lambda: all(all(watcher.latest(label)) for label in labels),
                60,
                "a pose and a reference from every robot",
            )
            watcher.wait_for(lambda: launcher.poll() is not None, 80, "the launch to finish")
    assert launcher.returncode == 0
    # Through both transitions (8–14 s after the start) every robot stays close to its slot:
    # the references carry Ḟ and F̈, so the slots' own motion is fed forward.
    t0 = _mission_start(record)
    worst = 0.0
    for label in labels:
        references = watcher.references[label]
        ref_times = np.array([r.t for r in references])
        # Pair each pose with the reference nearest in time: under load some samples drop.
        window = [p for p in watcher.poses[label] if t0 + 7.0 <= p.t <= t0 + 16.0]
        during = [slot_distance(p, references[int(np.argmin(np.abs(ref_times - p.t)))]) for p in window]
        assert len(during) > 100, f"{label}: too few samples during the transitions ({len(during)})"
        worst = max(worst, max(during))
    assert worst < 0.1, f"worst slot distance through the formation changes: {worst:.3f} m"
    # Formation commands were published for both levels and recorded.
    with record.open("rb") as stream:
        topics = {channel.topic for _, channel, _ in make_reader(stream).iter_messages()}
    prefix = f"fleet/{config.fleet.name}"
    assert {f"{prefix}/formation/1", f"{prefix}/formation/2"} <= topics


def _mission_start(record: Path) -> float:
    import json

    with record.open("rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages():
            if channel.topic.endswith("/mission"):
                return float(json.loads(message.data)["t0"])
    raise AssertionError("the recording has no mission message")


def test_sim_and_launch_agree(tmp_path: Path) -> None:
    config_path = write_config(tmp_path, schedule=[SCHEDULE[0]])
    sim_record, launch_record = tmp_path / "sim.mcap", tmp_path / "launch.mcap"
    result = run_fleet("sim", str(config_path), "--duration", "20", "--record", str(sim_record), timeout_s=120)
    assert result.returncode == 0, result.stderr
    with launched(
        config_path, "--duration", "20", "--record", str(launch_record), log_dir=tmp_path / "logs"
    ) as launcher:
        assert launcher.wait(timeout=120) == 0
    from fleet.observe.plot import load_run

    sim, live = load_run(sim_record), load_run(launch_record)
    assert set(sim.poses) == set(live.poses)
    for label in sim.poses:
        # Compare on time since each run's start: the same path, the same change at 8 s.
        s, lv = sim.poses[label], live.poses[label]
        for elapsed in (5.0, 12.0, 18.0):
            ps = [np.interp(sim.t0_s + elapsed, s[:, 0], s[:, k]) for k in (1, 2)]
            pl = [np.interp(live.t0_s + elapsed, lv[:, 0], lv[:, k]) for k in (1, 2)]
            gap = math.dist(ps, pl)
            assert gap < 0.15, f"{label} at {elapsed} s: sim and launch differ by {gap:.3f} m"
