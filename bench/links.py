"""Links like Wi-Fi: Example 1 with one follower (2/1/2) reaching its router through the link
emulator (tests/link_emulator.py), one run per link profile.

Per profile: the fleet starts with every follower on its slot; after SETTLE_S of the mission
the emulated robot's poses are compared for WINDOW_S with its ideal slot (the formation's
virtual leader from the leader's path at the pose's time, as bench/accuracy.py computes it):
RMS and worst. Stale: the fraction of its statuses (2 Hz) that say `stale`, and how often its
log said it stopped for a stale reference; without fleet time: the fraction that say `no-time`
(its bound went over `[time] max_uncertainty_s`: it held still), with the bound its statuses
stated; missing: the fraction of its control periods without a virtual leader of its own heard
(stale, no fleet time, or a period its loop missed on a loaded machine).
Its sibling 2/1/1, on loopback in the same run, is the control. About 4 minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import tempfile
import time
from pathlib import Path
from typing import Any

import benchlib
import numpy as np
from accuracy import ideal_slots
from link_emulator import LinkProfile
from wifi_fleet import WifiFleet, wifi_fleet

from fleet.contract.keys import Keys
from fleet.contract.wire import Mission, decode
from fleet.core.hierarchy import Label
from fleet.runtime.zenoh_session import get_all

ROBOT, SIBLING = Label(2, 1, 2), Label(2, 1, 1)
SETTLE_S = 8.0
WINDOW_S = 30.0
PROFILES: dict[str, LinkProfile] = {
    "5 ms": LinkProfile(latency_s=0.005),
    "30 ± 10 ms": LinkProfile(latency_s=0.03, jitter_s=0.01),
    "100 ± 30 ms": LinkProfile(latency_s=0.1, jitter_s=0.03),
    # 2 % of 200 ms slots are stalls: one every 10 s on average, 2 % of the time held.
    "30 ms, 2 % of 200 ms stalls": LinkProfile(
        latency_s=0.03, stall_probability=0.02, stall_s=0.2, stall_interval_s=0.2
    ),
}


def mission_t0(fleet: WifiFleet) -> float:
    replies = get_all(fleet.session, Keys(fleet.config.fleet.name).mission, 2.0).wait(3.0)
    for reply in replies:
        if reply.ok is not None:
            return decode(Mission, reply.ok.payload.to_bytes()).t0
    raise RuntimeError("the leader did not answer with the mission's start")


def slot_errors(fleet: WifiFleet, label: Label, t0: float, since_s: float, until_s: float) -> list[float]:
    """Distance of `label`'s poses stamped in [since, until] from its ideal slot at that time."""
    with fleet.watcher.lock:
        poses = sorted((p for p in fleet.watcher.poses.get(label, []) if since_s <= p.t <= until_s), key=lambda p: p.t)
    if not poses:
        return []
    index = fleet.config.robot_labels().index(label)
    times = np.array([p.t - t0 for p in poses])
    slots = ideal_slots(fleet.config, t0, times)[:, index, :]
    return [math.hypot(p.x - s[0], p.y - s[1]) for p, s in zip(poses, slots, strict=True)]


def summary(errors: list[float]) -> dict[str, float | int]:
    if not errors:
        return {"n": 0}
    return {
        "n": len(errors),
        "rms_mm": round(1000 * math.sqrt(sum(e * e for e in errors) / len(errors)), 2),
        "worst_mm": round(1000 * max(errors), 2),
    }


def run_profile(name: str, profile: LinkProfile, seed: int, window_s: float) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as directory, wifi_fleet(Path(directory), ROBOT, profile, seed=seed) as fleet:
        t0 = mission_t0(fleet)
        since = t0 + SETTLE_S
        time.sleep(max(0.0, since + window_s - time.time()) + 0.5)  # the last samples' latency
        until = since + window_s
        result: dict[str, Any] = {
            "profile": dataclasses.asdict(profile),
            "robot": summary(slot_errors(fleet, ROBOT, t0, since, until)),
            "stale_fraction": round(fleet.state_fraction("stale", since, until), 4),
            "no_time_fraction": round(fleet.state_fraction("no-time", since, until), 4),
            "clock_uncertainty_ms": benchlib.percentiles(fleet.clock_uncertainties_s(since, until), 1e3),
            "sibling_on_loopback": summary(slot_errors(fleet, SIBLING, t0, since, until)),
            "sibling_stale_fraction": round(fleet.state_fraction("stale", since, until, SIBLING), 4),
            "missing_fraction": round(fleet.missing_fraction(since, until), 4),
            "sibling_missing_fraction": round(fleet.missing_fraction(since, until, SIBLING), 4),
            "stale_transitions": fleet.agent_log.read_text(errors="replace").count("stale: stopping"),
            "stalls": fleet.emulator.stats.stalls,
            "bytes_per_s": {
                "up": round(fleet.emulator.stats.bytes_up / (time.time() - t0)),
                "down": round(fleet.emulator.stats.bytes_down / (time.time() - t0)),
            },
        }
    bound = result["clock_uncertainty_ms"]
    print(
        f"  {name}: RMS {result['robot'].get('rms_mm')} mm, worst {result['robot'].get('worst_mm')} mm, "
        f"stale {result['stale_fraction']:.2%}, no fleet time {result['no_time_fraction']:.2%} "
        f"(bound p50 {bound.get('p50', 0.0):.1f} ms, max {bound.get('max', 0.0):.1f} ms), "
        f"loopback sibling RMS {result['sibling_on_loopback'].get('rms_mm')} mm",
        flush=True,
    )
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--window", type=float, default=WINDOW_S, help="seconds measured per profile")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    run = benchlib.Run("links")
    rows = {name: run_profile(name, profile, args.seed, args.window) for name, profile in PROFILES.items()}
    line = "; ".join(
        f"{name}: {row['robot'].get('rms_mm')} mm RMS, {row['stale_fraction']:.1%} stale, "
        f"{row['no_time_fraction']:.1%} without fleet time"
        for name, row in rows.items()
    )
    run.finish({"settle_s": SETTLE_S, "window_s": args.window, "robot": str(ROBOT), "profiles": rows}, line)


if __name__ == "__main__":
    main()
