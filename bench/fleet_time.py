"""Fleet time on loopback: the estimate's error against the true injected offset.

A router (`fleet router`), a time server on one session and a client on another, in this process,
the client's wall clock injected `--offset` seconds ahead. Every 0.1 s after the warm-up, the
error is the client's fleet time minus the server's at the same monotonic instant (the truth:
both read one clock), and the clock-offset error is what the client reports minus the injected
offset. Both are compared with the uncertainty the client states.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import benchlib
from fleet_harness import write_config

from fleet.config import load_config
from fleet.contract.keys import Keys
from fleet.runtime.fleet_time import TimeClient, TimeServer
from fleet.runtime.zenoh_session import open_session


def run(offset_s: float, duration_s: float, warmup_s: float) -> dict[str, object]:
    with tempfile.TemporaryDirectory(prefix="bench-fleet-time-") as tmp:
        directory = Path(tmp)
        config_path = write_config(directory)
        config = load_config(config_path)
        keys = Keys(config.fleet.name)
        errors, offset_errors, uncertainties, outside = [], [], [], 0
        with (
            benchlib.Router(config_path, directory / "router.log"),
            open_session(config.zenoh) as server_session,
            open_session(config.zenoh) as client_session,
            TimeServer(server_session, keys) as server,
            TimeClient(client_session, keys, wall=lambda: time.time() + offset_s) as client,
        ):
            time.sleep(warmup_s)
            deadline = time.monotonic() + duration_s
            while time.monotonic() < deadline:
                now = time.monotonic()
                estimate, served = client.estimate(now), server.served(now)
                if estimate is not None and served is not None:
                    error = estimate.fleet_time_s(now) - served[0]
                    errors.append(abs(error))
                    uncertainties.append(estimate.uncertainty_s)
                    outside += abs(error) > estimate.uncertainty_s
                    reported = client.clock_offset_s()
                    if reported is not None:  # against the injection (the root serves this host's clock)
                        offset_errors.append(abs(reported - offset_s))
                time.sleep(0.1)
        return {
            "injected_offset_s": offset_s,
            "error_us": benchlib.percentiles(errors, 1e6),
            "clock_offset_error_us": benchlib.percentiles(offset_errors, 1e6),
            "uncertainty_us": benchlib.percentiles(uncertainties, 1e6),
            "outside_uncertainty": outside,
        }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--offset", type=float, default=120.0, help="the client's wall clock ahead by (s)")
    parser.add_argument("--duration", type=float, default=30.0)
    parser.add_argument("--warmup", type=float, default=3.0)
    args = parser.parse_args()
    bench = benchlib.Run("fleet_time")
    results = run(args.offset, args.duration, args.warmup)
    e, u = results["error_us"], results["uncertainty_us"]
    assert isinstance(e, dict) and isinstance(u, dict)
    bench.finish(
        results,
        f"loopback error p50 {e.get('p50')} µs, p99 {e.get('p99')} µs, max {e.get('max')} µs;"
        f" stated uncertainty p50 {u.get('p50')} µs; outside it {results['outside_uncertainty']}",
    )


if __name__ == "__main__":
    main()
