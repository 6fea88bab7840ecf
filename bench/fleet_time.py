"""Fleet time on loopback and through the emulated Wi-Fi: the estimate's error against the truth.

A router (`fleet router`), a time server on one session and a client on another, in this process,
the client's wall clock injected `--offset` seconds ahead. Every 0.1 s after the warm-up, the
error is the client's fleet time minus the server's at the same monotonic instant (the truth:
both read one clock), and the clock-offset error is what the client reports minus the injected
offset. Both are compared with the uncertainty the client states. Behind the link emulator
(tests/link_emulator.py) the client's session reaches the router through it; the goal is an
error of at most half the jitter.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path

import benchlib
from fleet_harness import write_config
from link_emulator import LinkEmulator, LinkProfile

from fleet.config import load_config
from fleet.contract.keys import Keys
from fleet.runtime.fleet_time import TimeClient, TimeServer
from fleet.runtime.zenoh_session import open_session

LINKS: dict[str, LinkProfile | None] = {
    "loopback": None,
    "30 ± 10 ms": LinkProfile(latency_s=0.030, jitter_s=0.010),
    "100 ± 30 ms": LinkProfile(latency_s=0.100, jitter_s=0.030),
}


def run(offset_s: float, duration_s: float, warmup_s: float, link: LinkProfile | None) -> dict[str, object]:
    """The client on loopback (`link` None) or behind the link emulator between it and the router."""
    with tempfile.TemporaryDirectory(prefix="bench-fleet-time-") as tmp, ExitStack() as stack:
        directory = Path(tmp)
        config_path = write_config(directory)
        config = load_config(config_path)
        keys = Keys(config.fleet.name)
        client_table = config.zenoh
        stack.enter_context(benchlib.Router(config_path, directory / "router.log"))
        if link is not None:
            port = int(config.zenoh.router.rsplit(":", 1)[1])
            emulator = stack.enter_context(LinkEmulator(port, link, seed=1, max_duration_s=duration_s + 60.0))
            client_table = config.zenoh.model_copy(update={"connect": [emulator.endpoint]})
        server_session = stack.enter_context(open_session(config.zenoh))
        client_session = stack.enter_context(open_session(client_table))
        server = stack.enter_context(TimeServer(server_session, keys))
        # The router serves fleet time too; the client hears only this server, whose time is the truth.
        client = stack.enter_context(
            TimeClient(
                client_session,
                keys,
                wall=lambda: time.time() + offset_s,
                accept=lambda reply: reply.server == server.server_id,
            )
        )
        errors, offset_errors, uncertainties, outside = [], [], [], 0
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
            "link": None if link is None else dataclasses.asdict(link),
            "injected_offset_s": offset_s,
            "error_us": benchlib.percentiles(errors, 1e6),
            "clock_offset_error_us": benchlib.percentiles(offset_errors, 1e6),
            "uncertainty_us": benchlib.percentiles(uncertainties, 1e6),
            "outside_uncertainty": outside,
        }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--offset", type=float, default=120.0, help="the client's wall clock ahead by (s)")
    parser.add_argument("--duration", type=float, default=30.0, help="seconds measured per link")
    parser.add_argument("--warmup", type=float, default=3.0)
    parser.add_argument("--links", default=",".join(LINKS), help=f"comma-separated, of {', '.join(LINKS)}")
    args = parser.parse_args()
    names = [n for n in args.links.split(",") if n]
    unknown = [n for n in names if n not in LINKS]
    if unknown:
        parser.error(f"--links: unknown {unknown}; known: {list(LINKS)}")
    bench = benchlib.Run("fleet_time")
    results = {name: run(args.offset, args.duration, args.warmup, LINKS[name]) for name in names}
    summary = []
    for name, r in results.items():
        e, u = r["error_us"], r["uncertainty_us"]
        assert isinstance(e, dict) and isinstance(u, dict)
        summary.append(
            f"{name}: error p50 {e.get('p50')} µs, max {e.get('max')} µs, bound p50 {u.get('p50')} µs, "
            f"outside {r['outside_uncertainty']}"
        )
    bench.finish({"links": results}, "; ".join(summary))


if __name__ == "__main__":
    main()
