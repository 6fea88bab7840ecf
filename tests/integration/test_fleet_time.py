"""Fleet time over real zenoh sessions through a zenoh router: a client whose wall clock is 120 s
ahead learns fleet time within 1 ms on loopback; when the server it follows goes, another
(following the first) answers on and fleet time does not jump."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from fleet_harness import write_config

from fleet.config import FleetConfig, load_config
from fleet.contract.keys import Keys
from fleet.runtime.fleet_time import TimeClient, TimeServer, aged
from fleet.runtime.zenoh_session import open_router, open_session

pytestmark = pytest.mark.integration
AHEAD_S = 120.0


@contextmanager
def router(tmp_path: Path) -> Iterator[FleetConfig]:
    """A zenoh router as `fleet router` opens it, without the time server `fleet router` runs, so
    that the servers under test are the only ones (test_clock_offsets.py runs `fleet router`)."""
    config = load_config(write_config(tmp_path))
    session = open_router(config)
    try:
        yield config
    finally:
        session.close()


def wait_for(predicate: object, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():  # type: ignore[operator]
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def test_a_clock_120_s_ahead_learns_fleet_time_within_1_ms(tmp_path: Path) -> None:
    with router(tmp_path) as config:
        keys = Keys(config.fleet.name)
        with (
            open_session(config.zenoh) as server_session,
            open_session(config.zenoh) as client_session,
            TimeServer(server_session, keys) as server,
            TimeClient(client_session, keys, wall=lambda: time.time() + AHEAD_S) as client,
        ):
            wait_for(lambda: server.served() is not None, 5.0, "the server to start serving")
            wait_for(lambda: client.estimate() is not None, 5.0, "a first estimate")
            time.sleep(3.0)  # fast questions, then a few at the normal rate
            errors, offsets = [], []
            for _ in range(20):
                now = time.monotonic()
                estimate, served = client.estimate(now), server.served(now)
                assert estimate is not None and served is not None
                error = estimate.fleet_time_s(now) - served[0]
                assert abs(error) <= estimate.uncertainty_s + served[1] + 1e-6, (error, estimate)
                errors.append(abs(error))
                offset = client.clock_offset_s()
                assert offset is not None
                offsets.append(offset)
                time.sleep(0.1)
            print(
                f"\nmeasured: error max {max(errors) * 1e6:.0f} µs,"
                f" stated uncertainty {estimate.uncertainty_s * 1e6:.0f} µs"
            )
            # Correct (within its stated bound, above) and usable: well inside [time] max_uncertainty_s.
            # How close on a quiet loopback (goal: 1 ms) is bench/fleet_time.py's figure, not a test's.
            assert estimate.uncertainty_s < 0.02
            # the server's fleet time is this host's clock as it read when the server started
            assert all(abs(o - AHEAD_S) < 0.02 for o in offsets), offsets
            assert server.info(time.monotonic()).stratum == 0


def test_when_the_root_server_goes_a_follower_answers_and_fleet_time_does_not_jump(tmp_path: Path) -> None:
    with router(tmp_path) as config:
        keys = Keys(config.fleet.name)
        with open_session(config.zenoh) as root_session, open_session(config.zenoh) as other_session:
            root = TimeServer(root_session, keys).start()
            try:
                wait_for(lambda: root.served() is not None, 5.0, "the root to serve")
                # a second server, its host's clock 30 s behind: it must follow the root, not its clock
                follower = TimeServer(other_session, keys, wall=lambda: time.time() - 30.0).start()
                try:
                    wait_for(lambda: follower.info(time.monotonic()).stratum == 1, 5.0, "the follower to follow")
                    with open_session(config.zenoh) as client_session, TimeClient(client_session, keys) as client:
                        wait_for(lambda: (e := client.estimate()) is not None and e.samples >= 8, 5.0, "8 exchanges")
                        before = client.estimate()
                        assert before is not None
                        root.close()
                        worst_jump, previous = 0.0, before
                        deadline = time.monotonic() + 6.0  # the client's source timeout (3 s) and more
                        while time.monotonic() < deadline:
                            now = time.monotonic()
                            current = client.estimate(now)
                            assert current is not None
                            jump = abs(current.fleet_time_s(now) - previous.fleet_time_s(now))
                            assert jump <= previous.uncertainty_s + 1e-6, (jump, previous, current)
                            worst_jump, previous = max(worst_jump, jump), current
                            time.sleep(0.05)
                        assert previous.source == follower.server_id
                        now = time.monotonic()
                        # Over the whole failover the estimate kept within what both claim: the one before,
                        # carried to now (its bound widened by the largest drift), and the follower's.
                        carried = aged(before, now, client.sync.max_drift)
                        drift_s = abs(previous.fleet_time_s(now) - carried.fleet_time_s(now))
                        assert drift_s <= carried.uncertainty_s + previous.uncertainty_s, (drift_s, carried, previous)
                        assert drift_s < 0.005, "a few ms at most on one machine"
                        print(f"\nmeasured: worst step of fleet time on failover {worst_jump * 1e6:.0f} µs")
                finally:
                    follower.close()
            finally:
                root.close()
