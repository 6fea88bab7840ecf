"""Wire cost: bytes per message, fleet.contract.wire encode/decode time, and publish-to-deliver time of a
pose over zenoh (client -> router -> client, as the fleet runs) against a raw TCP socket on
127.0.0.1, both between two processes in the same run.

One-way times: the sender stamps each pose's `t` with time.time() just before the put/send; the
receiving process (a child) stamps arrival with time.time() in its callback / recv loop, before
decoding. Both read the same system clock.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import timeit
from pathlib import Path

import benchlib

from fleet.contract.wire import Pose, Reference, Status, decode, encode

POSE = Pose(t=time.time(), x=12.345678, y=-3.21, theta=1.234, v=0.98, omega=0.1)
REFERENCE = Reference(
    t=time.time(),
    x=1.0,
    y=2.0,
    vx=0.5,
    vy=0.4,
    ax=0.01,
    ay=-0.02,
    theta=0.3,
    v=0.64,
    omega=0.1,
    leader_theta=0.2,
    leader_omega=0.1,
    leader_domega=0.0,
)
STATUS = Status(t=time.time(), state="running", tracking_error_m=0.01, missed_periods=3)


def codec() -> dict[str, object]:
    rows = {}
    for name, message in (("pose", POSE), ("reference", REFERENCE), ("status", STATUS)):
        payload = encode(message)
        model = type(message)
        count = 20000
        enc = min(timeit.repeat(lambda m=message: encode(m), number=count, repeat=3)) / count
        dec = min(timeit.repeat(lambda m=model, b=payload: decode(m, b), number=count, repeat=3)) / count
        rows[name] = {"bytes": len(payload), "encode_us": round(enc * 1e6, 2), "decode_us": round(dec * 1e6, 2)}
    return rows


# ----- the receiving child ---------------------------------------------------------------------
def child_zenoh(config_path: str, count: int) -> None:
    from fleet.config import load_config
    from fleet.runtime.zenoh_session import open_session

    config = load_config(config_path)
    arrivals: list[tuple[float, bytes]] = []
    done = threading.Event()

    def on_sample(sample: object) -> None:
        arrivals.append((time.time(), sample.payload.to_bytes()))  # type: ignore[attr-defined]
        if len(arrivals) >= count:
            done.set()

    with open_session(config.zenoh) as session:
        session.declare_subscriber(f"fleet/{config.fleet.name}/bench", on_sample)
        print("ready", flush=True)
        deadline = time.monotonic() + 120.0
        while not done.wait(0.5) and time.monotonic() < deadline:
            if arrivals and time.time() - arrivals[-1][0] > 2.0:  # the sender is done; some were lost
                break
    report(arrivals)


def child_tcp(port: int, count: int) -> None:
    arrivals: list[tuple[float, bytes]] = []
    with socket.create_connection(("127.0.0.1", port)) as sock:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        print("ready", flush=True)
        buffer = b""
        while len(arrivals) < count:
            chunk = sock.recv(65536)
            if not chunk:
                break
            now = time.time()
            buffer += chunk
            while len(buffer) >= 2 and len(buffer) >= 2 + struct.unpack("!H", buffer[:2])[0]:
                size = struct.unpack("!H", buffer[:2])[0]
                arrivals.append((now, buffer[2 : 2 + size]))
                buffer = buffer[2 + size :]
    report(arrivals)


def report(arrivals: list[tuple[float, bytes]]) -> None:
    delays = [arrival - decode(Pose, payload).t for arrival, payload in arrivals]
    print(json.dumps(delays), flush=True)


# ----- the sending parent ----------------------------------------------------------------------
def start_child(args: list[str]) -> subprocess.Popen[str]:
    child = subprocess.Popen(
        [sys.executable, __file__, *args],
        cwd=benchlib.REPO,
        stdout=subprocess.PIPE,
        text=True,
        env=dict(os.environ, PYTHONPATH=str(benchlib.BENCH)),
    )
    assert child.stdout is not None
    line = child.stdout.readline()
    if line.strip() != "ready":
        benchlib.stop_process(child)
        raise RuntimeError(f"receiver did not start: {line!r}")
    return child


def collect(child: subprocess.Popen[str], warmup: int) -> list[float]:
    assert child.stdout is not None
    try:
        out, _ = child.communicate(timeout=60.0)
    finally:
        benchlib.stop_process(child)
    return json.loads(out.strip().splitlines()[-1])[warmup:]


def paced(send: object, count: int, interval_s: float) -> None:
    next_send = time.monotonic()
    for _ in range(count):
        send(encode(Pose(t=time.time(), x=1.0, y=2.0, theta=0.5, v=1.0, omega=0.1)))  # type: ignore[operator]
        next_send += interval_s
        delay = next_send - time.monotonic()
        if delay > 0:
            time.sleep(delay)


def over_zenoh(count: int, warmup: int, interval_s: float) -> list[float]:
    import zenoh
    from fleet_harness import write_config

    from fleet.config import load_config
    from fleet.runtime.zenoh_session import open_session

    with tempfile.TemporaryDirectory(prefix="bench-wire-") as tmp:
        config_path = write_config(Path(tmp), benchlib.fleet_dict([1]))
        config = load_config(config_path)
        with benchlib.Router(config_path, Path(tmp) / "router.log"):
            with open_session(config.zenoh) as session:
                publisher = session.declare_publisher(
                    f"fleet/{config.fleet.name}/bench", congestion_control=zenoh.CongestionControl.DROP, express=True
                )
                child = start_child(["--child-zenoh", str(config_path), str(count + warmup)])
                try:
                    time.sleep(1.0)  # let the subscription reach the router
                    paced(publisher.put, count + warmup, interval_s)
                    delays = collect(child, warmup)
                finally:
                    benchlib.stop_process(child)
        benchlib.assert_gone(str(config_path))
    return delays


def over_tcp(count: int, warmup: int, interval_s: float) -> list[float]:
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen(1)
        child = start_child(["--child-tcp", str(server.getsockname()[1]), str(count + warmup)])
        try:
            connection, _ = server.accept()
            with connection:
                connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                paced(
                    lambda payload: connection.sendall(struct.pack("!H", len(payload)) + payload),
                    count + warmup,
                    interval_s,
                )
                return collect(child, warmup)
        finally:
            benchlib.stop_process(child)


def main() -> None:
    if len(sys.argv) == 4 and sys.argv[1] == "--child-zenoh":
        child_zenoh(sys.argv[2], int(sys.argv[3]))
        return
    if len(sys.argv) == 4 and sys.argv[1] == "--child-tcp":
        child_tcp(int(sys.argv[2]), int(sys.argv[3]))
        return
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--count", type=int, default=3000)
    parser.add_argument("--rate-hz", type=float, default=500.0, help="poses per second sent")
    args = parser.parse_args()
    run = benchlib.Run("wire_cost")
    sizes = codec()
    warmup = 100
    zenoh_delays = over_zenoh(args.count, warmup, 1.0 / args.rate_hz)
    tcp_delays = over_tcp(args.count, warmup, 1.0 / args.rate_hz)
    z, t = benchlib.percentiles(zenoh_delays, 1e6), benchlib.percentiles(tcp_delays, 1e6)
    results = {
        "codec": sizes,
        "rate_hz": args.rate_hz,
        "zenoh_via_router_us": z,
        "raw_tcp_us": t,
        "lost_zenoh": args.count - len(zenoh_delays),
        "lost_tcp": args.count - len(tcp_delays),
    }
    p = sizes["pose"]
    summary = (
        f"pose {p['bytes']} B, encode {p['encode_us']} us, decode {p['decode_us']} us; publish->deliver p50/p99 "
        f"zenoh via router {z['p50']:.0f}/{z['p99']:.0f} us, raw TCP {t['p50']:.0f}/{t['p99']:.0f} us"
    )
    run.finish(results, summary)


if __name__ == "__main__":
    main()
