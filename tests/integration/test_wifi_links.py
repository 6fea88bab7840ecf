"""One robot of Example 1 on an emulated Wi-Fi link (tests/link_emulator.py): its formation holds
at 30 ± 10 ms; on a hard cut it stops rather than drifts, and it returns to its slot after."""

from __future__ import annotations

import math
import time
from pathlib import Path

import pytest
from link_emulator import LinkProfile
from wifi_fleet import wifi_fleet

from fleet.core.hierarchy import Label

pytestmark = pytest.mark.integration

ROBOT = Label(2, 1, 2)
WIFI = LinkProfile(latency_s=0.03, jitter_s=0.01)


def test_the_formation_holds_at_30_ms_with_10_ms_of_jitter(tmp_path: Path) -> None:
    with wifi_fleet(tmp_path, ROBOT, WIFI, seed=11) as fleet:
        time.sleep(6.0)  # the fleet's start: from rest to 1 m/s at once
        start = time.time()
        time.sleep(10.0)
        errors = fleet.slot_errors(start, time.time())
        stale = fleet.state_fraction("stale", start, time.time() - 0.5)
        assert fleet.emulator.stats.bytes_up > 0 and fleet.emulator.stats.bytes_down > 0, "not through the link"
    assert len(errors) > 200, f"too few of the robot's poses were heard: {len(errors)}"
    rms = math.sqrt(sum(e * e for e in errors) / len(errors))
    print(f"\nmeasured at 30 ± 10 ms: RMS {rms * 1000:.1f} mm, worst {max(errors) * 1000:.1f} mm, stale {stale:.1%}")
    # Measured: RMS and worst under 1 mm (on loopback about 0.1 mm); the bounds allow a loaded machine.
    assert max(errors) < 0.1, f"worst slot distance {max(errors):.3f} m"
    assert rms < 0.03, f"RMS slot distance {rms:.3f} m"
    assert stale < 0.05, f"stale {stale:.1%} of the periods"


def test_a_cut_robot_stops_and_returns_to_its_slot_after_the_link_is_back(tmp_path: Path) -> None:
    with wifi_fleet(tmp_path, ROBOT, WIFI, seed=12) as fleet:
        w = fleet.watcher
        time.sleep(2.0)
        before, _ = w.latest(ROBOT)
        assert before is not None and before.v > 0.5, "the robot should be moving"
        cut_at = time.time()
        fleet.emulator.cut()
        # Beyond the lease (1 s) the router drops the robot's session: its token goes.
        w.wait_for(lambda: not fleet.alive(ROBOT), 5, "the cut robot's liveliness token to go")
        gone_s = time.time() - cut_at
        time.sleep(max(0.0, 3.0 - (time.time() - cut_at)))
        fleet.emulator.restore()
        restored_at = time.time()
        w.wait_for(
            lambda: bool(w.statuses[ROBOT]) and w.statuses[ROBOT][-1].t > restored_at,
            20,
            "the robot heard again after the restore",
        )
        back_s = w.statuses[ROBOT][-1].t - restored_at
        # It stopped: the first pose heard after the cut is about stale_after_s of travel from the last
        # one before (a robot that drove on would have covered the whole 3 s gap at 1 m/s).
        after = next(p for p in sorted(w.poses[ROBOT], key=lambda p: p.t) if p.t > cut_at + 1.0)
        travelled = math.hypot(after.x - before.x, after.y - before.y)
        # Anything it said from inside the cut, once its reference was stale, says it stood still.
        moving_in_cut = [p for p in w.poses[ROBOT] if cut_at + 1.0 < p.t < restored_at and p.v != 0.0]
        time.sleep(12.0)
        _, reference = w.latest(ROBOT)
        pose, _ = w.latest(ROBOT)
        assert pose is not None and reference is not None
        errors = fleet.slot_errors(time.time() - 1.0, time.time())
        log = fleet.agent_log.read_text(errors="replace")
    print(
        f"\nmeasured: token gone {gone_s:.2f} s after the cut, heard {back_s:.2f} s after the restore, "
        f"travelled {travelled:.2f} m over {after.t - before.t:.2f} s, slot distance 12 s later "
        f"{max(errors) * 1000:.1f} mm"
    )
    assert "stale" in log, "the agent should have said its reference went stale"
    assert travelled < 1.2, f"the robot moved {travelled:.2f} m through the cut"
    assert not moving_in_cut, f"poses from inside the cut show motion: {moving_in_cut[:3]}"
    assert errors and max(errors) < 0.1, f"not back on its slot 12 s after the restore: {errors[-3:]}"
