"""The link emulator with plain sockets: latency, order under jitter, bandwidth, stalls, cuts.

Bounds leave room for a loaded 2-core machine: the emulator may be late (a busy loop), never early.
"""

from __future__ import annotations

import itertools
import socket
import struct
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import pytest
from link_emulator import LinkEmulator, LinkProfile

MESSAGE = struct.Struct("!Id")  # sequence number, monotonic send time


@contextmanager
def echo_server() -> Iterator[int]:
    """A TCP server on loopback that echoes every connection back; yields its port."""
    listener = socket.create_server(("127.0.0.1", 0))
    listener.settimeout(0.1)
    stop = threading.Event()
    threads: list[threading.Thread] = []

    def echo(conn: socket.socket) -> None:
        with conn:
            conn.settimeout(0.1)
            while not stop.is_set():
                try:
                    data = conn.recv(65536)
                except TimeoutError:
                    continue
                except OSError:
                    return
                if not data:
                    return
                conn.sendall(data)

    def serve() -> None:
        while not stop.is_set():
            try:
                conn, _ = listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            thread = threading.Thread(target=echo, args=(conn,), daemon=True)
            thread.start()
            threads.append(thread)

    server = threading.Thread(target=serve, daemon=True)
    server.start()
    try:
        yield int(listener.getsockname()[1])
    finally:
        stop.set()
        server.join(2.0)
        listener.close()
        for thread in threads:
            thread.join(2.0)


def connect(emu: LinkEmulator) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", emu.port), timeout=5.0)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return sock


def recv_exactly(sock: socket.socket, n: int) -> bytes:
    data = b""
    while len(data) < n:
        chunk = sock.recv(n - len(data))
        if not chunk:
            raise ConnectionError("closed early")
        data += chunk
    return data


def round_trip_s(sock: socket.socket) -> float:
    start = time.monotonic()
    sock.sendall(b"x")
    recv_exactly(sock, 1)
    return time.monotonic() - start


def stream(sock: socket.socket, count: int, period_s: float) -> list[tuple[int, float, float]]:
    """Send `count` numbered, timestamped messages every `period_s` while reading the echoes:
    (number, sent, received) per message, in the order received."""
    received: list[tuple[int, float, float]] = []

    def reader() -> None:
        for _ in range(count):
            number, sent = MESSAGE.unpack(recv_exactly(sock, MESSAGE.size))
            received.append((number, sent, time.monotonic()))

    thread = threading.Thread(target=reader, daemon=True)
    thread.start()
    for number in range(count):
        sock.sendall(MESSAGE.pack(number, time.monotonic()))
        time.sleep(period_s)
    thread.join(15.0)
    assert not thread.is_alive(), f"only {len(received)} of {count} messages came back"
    return received


def test_added_latency_is_measured_within_bounds() -> None:
    with echo_server() as port, LinkEmulator(port, LinkProfile(latency_s=0.05)) as emu, connect(emu) as sock:
        rtts = sorted(round_trip_s(sock) for _ in range(10))
    # 50 ms each way: never less than 100 ms, and on a loaded machine not much more.
    assert rtts[0] >= 0.099, rtts
    assert rtts[len(rtts) // 2] < 0.13, rtts


def test_order_is_kept_under_jitter_and_delays_stay_within_the_jitter() -> None:
    profile = LinkProfile(latency_s=0.02, jitter_s=0.015)
    with echo_server() as port, LinkEmulator(port, profile, seed=7) as emu, connect(emu) as sock:
        received = stream(sock, 150, 0.002)
    assert [number for number, _, _ in received] == list(range(150)), "TCP order must be kept"
    delays = [got - sent for _, sent, got in received]
    # Two passes, each 5..35 ms: at least 10 ms, and spread out by the jitter.
    assert min(delays) >= 0.0099, min(delays)
    assert max(delays) - min(delays) > 0.01, "the jitter should spread the delays"
    assert sorted(delays)[len(delays) // 2] < 0.1


def test_the_bandwidth_cap_holds() -> None:
    rate = 100_000.0
    payload = bytes(200_000)
    with (
        echo_server() as port,
        LinkEmulator(port, LinkProfile(bandwidth_bytes_per_s=rate)) as emu,
        connect(emu) as sock,
    ):
        start = time.monotonic()
        sender = threading.Thread(target=sock.sendall, args=(payload,), daemon=True)
        sender.start()
        recv_exactly(sock, len(payload))
        elapsed_s = time.monotonic() - start
        sender.join(5.0)
        assert emu.stats.bytes_up == emu.stats.bytes_down == len(payload)
    # Capped each way, pipelined: about len/rate (2 s); the bucket's burst allows a little less.
    assert elapsed_s >= 0.95 * len(payload) / rate, elapsed_s
    assert elapsed_s < 1.5 * len(payload) / rate, elapsed_s


def test_a_stall_holds_data_then_releases_all_of_it() -> None:
    with echo_server() as port, LinkEmulator(port, LinkProfile(latency_s=0.005)) as emu, connect(emu) as sock:
        timer = threading.Timer(0.3, emu.stall, args=(0.4,))
        timer.start()
        received = stream(sock, 100, 0.01)
        timer.join()
    assert [number for number, _, _ in received] == list(range(100)), "a stall loses nothing"
    gaps = [b[2] - a[2] for a, b in itertools.pairwise(received)]
    assert max(gaps) >= 0.35, f"no gap of the stall's length: {max(gaps):.3f} s"
    assert sum(gap > 0.2 for gap in gaps) == 1, "one stall, one gap"
    worst = max(got - sent for _, sent, got in received)
    # Held for the stall's 0.4 s, and not for good; a loaded machine delays the emulator's threads on
    # top of it (0.38 s more was measured in a CI run beside other work).
    assert 0.35 <= worst < 0.4 + 0.5, worst


def test_random_stalls_follow_their_probability() -> None:
    profile = LinkProfile(stall_probability=1.0, stall_s=0.15, stall_interval_s=0.05)
    with echo_server() as port, LinkEmulator(port, profile, seed=1) as emu, connect(emu) as sock:
        received = stream(sock, 60, 0.01)
        stalls = emu.stats.stalls
    assert [number for number, _, _ in received] == list(range(60))
    gaps = [b[2] - a[2] for a, b in itertools.pairwise(received)]
    assert stalls >= 2, stalls
    assert max(gaps) >= 0.1, max(gaps)


def test_a_cut_stops_data_and_restore_resumes_it() -> None:
    with echo_server() as port, LinkEmulator(port) as emu, connect(emu) as sock:
        assert round_trip_s(sock) < 0.5
        emu.cut()
        sock.sendall(b"held")
        sock.settimeout(0.6)
        with pytest.raises(TimeoutError):
            sock.recv(16)
        emu.restore()
        sock.settimeout(2.0)
        start = time.monotonic()
        assert recv_exactly(sock, 4) == b"held"
        assert time.monotonic() - start < 0.5


def test_a_closing_cut_resets_connections_and_refuses_new_ones_until_restored() -> None:
    with echo_server() as port, LinkEmulator(port) as emu:
        with connect(emu) as sock:
            assert round_trip_s(sock) < 0.5
            emu.cut(close_connections=True)
            sock.settimeout(2.0)
            try:
                assert sock.recv(16) == b""
            except ConnectionResetError:
                pass
        with connect(emu) as refused:
            refused.settimeout(2.0)
            try:
                assert refused.recv(16) == b""
            except ConnectionResetError:
                pass
        assert emu.stats.refused >= 1
        emu.restore()
        with connect(emu) as sock:
            assert round_trip_s(sock) < 0.5


def test_close_ends_the_thread_and_the_listening_socket() -> None:
    before = threading.active_count()
    with echo_server() as port:
        emu = LinkEmulator(port).start()
        with connect(emu) as sock:
            assert round_trip_s(sock) < 0.5
            emu.close()
            sock.settimeout(2.0)
            try:
                assert sock.recv(16) == b""
            except ConnectionResetError:
                pass
        with pytest.raises(OSError):
            socket.create_connection(("127.0.0.1", emu.port), timeout=1.0).close()
        emu.close()  # idempotent
    assert threading.active_count() <= before


def test_it_stops_by_itself_after_max_duration() -> None:
    with echo_server() as port:
        emu = LinkEmulator(port, max_duration_s=0.3).start()
        time.sleep(0.8)
        with pytest.raises(OSError):
            socket.create_connection(("127.0.0.1", emu.port), timeout=1.0).close()
        emu.close()
        assert emu._thread is not None and not emu._thread.is_alive()


def test_bad_profiles_are_refused() -> None:
    with pytest.raises(ValueError):
        LinkProfile(latency_s=-0.1)
    with pytest.raises(ValueError):
        LinkProfile(stall_probability=1.5)
    with pytest.raises(ValueError):
        LinkProfile(bandwidth_bytes_per_s=0.0)
