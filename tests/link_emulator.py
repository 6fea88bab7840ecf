"""A link like Wi-Fi between a robot's zenoh session and its router: a TCP proxy on loopback.

This kernel refuses `tc qdisc ... netem`, so the link is emulated in user space. The proxy
listens on 127.0.0.1 and forwards every connection to a target port. Per direction it adds a
latency (fixed plus uniform jitter), caps the bandwidth (token bucket), stalls (with a
probability per interval it holds all data for a while, as TCP over a lossy radio stalls
rather than drops) and cuts the link on demand. TCP keeps order, so a chunk is never released
before the one read ahead of it: jittered release times are made monotone per direction.

The emulator runs an asyncio loop on a thread of its own; tests change it at run time
(`set`, `stall`, `cut`, `restore`). It is seeded, bounded (it stops by itself after
`max_duration_s`, and reads no further ahead than `window_bytes` per direction) and closes
every socket and its thread on `close()`; use it as a context manager.
"""

from __future__ import annotations

import asyncio
import dataclasses
import random
import threading
import time
from collections import deque
from collections.abc import Coroutine
from dataclasses import dataclass
from types import TracebackType
from typing import Any

LOOPBACK = "127.0.0.1"
READ_BYTES = 65536
CUT_POLL_S = 0.005
"""How often a writer held by a cut looks again (a cut ends only when a test says so)."""


@dataclass(frozen=True)
class LinkProfile:
    """What the link does to each direction (the same profile, independent draws, both ways)."""

    latency_s: float = 0.0
    """Fixed one-way delay."""
    jitter_s: float = 0.0
    """Each chunk's delay is latency_s + uniform(−jitter_s, +jitter_s), at least 0, and never
    releases a chunk before the previous one."""
    bandwidth_bytes_per_s: float | None = None
    """Token-bucket cap per direction; None: uncapped."""
    burst_bytes: int = 4096
    """The bucket's depth: bytes that may leave at once after a quiet spell."""
    stall_probability: float = 0.0
    """Chance, every stall_interval_s, that the radio stalls (both directions) for stall_s."""
    stall_s: float = 0.2
    stall_interval_s: float = 0.1

    def __post_init__(self) -> None:
        if self.latency_s < 0 or self.jitter_s < 0 or self.stall_s < 0:
            raise ValueError(f"latency, jitter and stall must be >= 0: {self}")
        if self.bandwidth_bytes_per_s is not None and self.bandwidth_bytes_per_s <= 0:
            raise ValueError(f"bandwidth_bytes_per_s must be > 0 or None: {self}")
        if self.burst_bytes < 1 or self.stall_interval_s <= 0 or not 0.0 <= self.stall_probability <= 1.0:
            raise ValueError(f"burst_bytes >= 1, stall_interval_s > 0, 0 <= stall_probability <= 1: {self}")


@dataclass
class LinkStats:
    """What went through the link; read from any thread (plain counters)."""

    connections: int = 0
    refused: int = 0
    bytes_up: int = 0
    """Client to target (robot to router)."""
    bytes_down: int = 0
    stalls: int = 0


class _Bucket:
    """A token bucket on the monotonic clock: `take(n)` waits until n bytes may leave."""

    def __init__(self) -> None:
        self.tokens = 0.0
        self.stamp_s = time.monotonic()

    async def take(self, n: int, rate: float, depth: int) -> None:
        now = time.monotonic()
        self.tokens = min(float(depth), self.tokens + (now - self.stamp_s) * rate)
        self.stamp_s = now
        if self.tokens < n:
            await asyncio.sleep((n - self.tokens) / rate)
            self.stamp_s = time.monotonic()
            self.tokens = float(n)
        self.tokens -= n


class _Pipe:
    """One direction of one connection: a reader that stamps release times, a writer that keeps them."""

    def __init__(
        self,
        emulator: LinkEmulator,
        src: asyncio.StreamReader,
        dst: asyncio.StreamWriter,
        rng: random.Random,
        up: bool,
    ) -> None:
        self.emulator, self.src, self.dst, self.rng, self.up = emulator, src, dst, rng, up
        self.queue: deque[tuple[float, bytes]] = deque()
        self.pending_bytes = 0
        self.last_release_s = 0.0
        self.has_data = asyncio.Event()
        self.has_room = asyncio.Event()
        self.bucket = _Bucket()

    async def read(self) -> None:
        while True:
            while self.pending_bytes >= self.emulator.window_bytes:
                self.has_room.clear()
                await self.has_room.wait()
            data = await self.src.read(READ_BYTES)
            profile = self.emulator.profile
            delay_s = max(0.0, profile.latency_s + self.rng.uniform(-profile.jitter_s, profile.jitter_s))
            self.last_release_s = max(self.last_release_s, time.monotonic() + delay_s)
            self.queue.append((self.last_release_s, data))
            self.pending_bytes += len(data)
            self.has_data.set()
            if not data:  # end of stream, released in order like any data
                return

    async def write(self) -> None:
        while True:
            while not self.queue:
                self.has_data.clear()
                await self.has_data.wait()
            release_s, data = self.queue[0]
            await self.emulator._held_until(release_s)
            if not data:
                if self.dst.can_write_eof():
                    self.dst.write_eof()
                return
            profile = self.emulator.profile
            rate = profile.bandwidth_bytes_per_s
            step = len(data) if rate is None else profile.burst_bytes
            for start in range(0, len(data), step):
                piece = data[start : start + step]
                if rate is not None:
                    await self.bucket.take(len(piece), rate, profile.burst_bytes)
                    await self.emulator._held_until(0.0)  # a stall or cut may have begun meanwhile
                if self.up:  # counted before it leaves, so a reader that has it sees it counted
                    self.emulator.stats.bytes_up += len(piece)
                else:
                    self.emulator.stats.bytes_down += len(piece)
                self.dst.write(piece)
                await self.dst.drain()
            self.queue.popleft()
            self.pending_bytes -= len(data)
            self.has_room.set()


class LinkEmulator:
    """A TCP proxy on 127.0.0.1 to `target_port` that behaves like a radio link.

    `emu.port` is where to connect instead of the target. Change it at run time with
    `set(latency_s=..., jitter_s=..., bandwidth_bytes_per_s=..., stall_probability=...,
    stall_s=..., stall_interval_s=...)`, `stall(duration_s)`, `cut(close_connections=False)`
    and `restore()`.
    """

    def __init__(
        self,
        target_port: int,
        profile: LinkProfile | None = None,
        *,
        listen_port: int = 0,
        seed: int = 0,
        max_duration_s: float = 600.0,
        window_bytes: int = 1 << 20,
    ) -> None:
        if max_duration_s <= 0 or window_bytes < 1:
            raise ValueError("max_duration_s and window_bytes must be positive")
        self.target_port = target_port
        self.profile = profile or LinkProfile()
        self.window_bytes = window_bytes
        self.max_duration_s = max_duration_s
        self.stats = LinkStats()
        self._listen_port = listen_port
        self._seed = seed
        self._stall_rng = random.Random(f"{seed}/stalls")
        self._stall_until_s = 0.0
        self._cut = False
        self._refusing = False
        self._loop = asyncio.new_event_loop()
        self._server: asyncio.Server | None = None
        self._tasks: set[asyncio.Task[Any]] = set()
        self._writers: set[asyncio.StreamWriter] = set()
        self._thread: threading.Thread | None = None
        self._closed = False
        self.port = 0

    # ----- lifecycle ----------------------------------------------------------------------
    def start(self) -> LinkEmulator:
        """Listen (the port is known when this returns) and serve on a thread of its own."""
        if self._thread is not None:
            raise RuntimeError("the emulator is already started")
        ready = threading.Event()
        failure: list[BaseException] = []

        def run() -> None:
            asyncio.set_event_loop(self._loop)
            try:
                self._server = self._loop.run_until_complete(
                    asyncio.start_server(self._on_client, LOOPBACK, self._listen_port)
                )
                self.port = int(self._server.sockets[0].getsockname()[1])
            except BaseException as error:  # reported to start()'s caller
                failure.append(error)
                ready.set()
                return
            self._spawn(self._stall_ticker())
            self._loop.call_later(self.max_duration_s, lambda: self._spawn(self._shutdown()))
            ready.set()
            self._loop.run_forever()
            self._loop.close()

        self._thread = threading.Thread(target=run, name=f"link-emulator-{self.target_port}", daemon=True)
        self._thread.start()
        ready.wait(10.0)
        if failure:
            self._thread.join(5.0)
            raise failure[0]
        return self

    def close(self, timeout_s: float = 5.0) -> None:
        """Close every connection, the listening socket and the thread (idempotent)."""
        if self._closed or self._thread is None:
            self._closed = True
            return
        self._closed = True
        try:
            asyncio.run_coroutine_threadsafe(self._shutdown(), self._loop)
        except RuntimeError:
            pass  # the loop already stopped itself (max_duration_s)
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            raise RuntimeError("the link emulator's thread did not stop")

    def __enter__(self) -> LinkEmulator:
        return self.start() if self._thread is None else self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None
    ) -> None:
        self.close()

    @property
    def endpoint(self) -> str:
        """The zenoh endpoint of the emulated link, e.g. tcp/127.0.0.1:40123."""
        return f"tcp/{LOOPBACK}:{self.port}"

    # ----- control (any thread) -----------------------------------------------------------
    def set(self, **changes: Any) -> LinkProfile:
        """Change the profile's named fields from now on (data already read keeps its release time)."""
        self.profile = dataclasses.replace(self.profile, **changes)
        return self.profile

    def stall(self, duration_s: float) -> None:
        """Hold all data, both ways, from now for `duration_s` (a stall decided by the test)."""
        self._stall_until_s = max(self._stall_until_s, time.monotonic() + duration_s)
        self.stats.stalls += 1

    def cut(self, close_connections: bool = False) -> None:
        """A hard cut: nothing is forwarded until `restore()`. With `close_connections`, every
        connection is reset and new ones are refused (a robot out of range whose router gave up);
        without, connections stay open and their data waits (a radio shadow)."""
        self._cut = True
        if close_connections:
            self._refusing = True
            self._call(self._reset_all())

    def restore(self) -> None:
        """End a cut: held data flows again, new connections are accepted."""
        self._refusing = False
        self._cut = False

    @property
    def is_cut(self) -> bool:
        return self._cut

    def stalled(self) -> bool:
        return time.monotonic() < self._stall_until_s

    # ----- inside the loop ----------------------------------------------------------------
    def _call(self, coroutine: Coroutine[Any, Any, None], timeout_s: float = 5.0) -> None:
        if self._thread is None or not self._loop.is_running():
            coroutine.close()
            return
        asyncio.run_coroutine_threadsafe(coroutine, self._loop).result(timeout_s)

    def _spawn(self, coroutine: Coroutine[Any, Any, None]) -> asyncio.Task[None]:
        task = self._loop.create_task(coroutine)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    async def _held_until(self, release_s: float) -> None:
        """Return at `release_s`, or later while the link is stalled or cut."""
        while True:
            now = time.monotonic()
            wait_s = max(release_s, self._stall_until_s) - now
            if self._cut:
                wait_s = max(wait_s, CUT_POLL_S)
            if wait_s <= 0:
                return
            await asyncio.sleep(min(wait_s, CUT_POLL_S) if self._cut else wait_s)

    async def _stall_ticker(self) -> None:
        while True:
            profile = self.profile
            await asyncio.sleep(profile.stall_interval_s)
            if profile.stall_probability > 0 and not self.stalled():
                if self._stall_rng.random() < profile.stall_probability:
                    self.stall(profile.stall_s)

    async def _on_client(self, client_reader: asyncio.StreamReader, client_writer: asyncio.StreamWriter) -> None:
        if self._refusing or self._closed:
            self.stats.refused += 1
            client_writer.transport.abort()
            return
        try:
            target_reader, target_writer = await asyncio.open_connection(LOOPBACK, self.target_port)
        except OSError:
            self.stats.refused += 1
            client_writer.transport.abort()
            return
        number = self.stats.connections
        self.stats.connections += 1
        self._writers |= {client_writer, target_writer}
        up = _Pipe(self, client_reader, target_writer, random.Random(f"{self._seed}/{number}/up"), up=True)
        down = _Pipe(self, target_reader, client_writer, random.Random(f"{self._seed}/{number}/down"), up=False)
        pumps = [self._spawn(coro) for coro in (up.read(), up.write(), down.read(), down.write())]
        try:
            # Until both directions have delivered their end of stream, or either side fails.
            pending: set[asyncio.Task[None]] = set(pumps)
            while pending and not (pumps[1].done() and pumps[3].done()):
                done, pending = await asyncio.wait(pending, return_when=asyncio.FIRST_COMPLETED)
                if any(not task.cancelled() and task.exception() is not None for task in done):
                    break  # one side went away: the connection ends both ways
        except asyncio.CancelledError:
            pass  # the emulator is closing
        finally:
            for task in pumps:
                task.cancel()
            for writer in (client_writer, target_writer):
                writer.transport.abort()
                self._writers.discard(writer)

    async def _reset_all(self) -> None:
        for writer in list(self._writers):
            writer.transport.abort()
        self._writers.clear()

    async def _shutdown(self) -> None:
        self._closed = True
        if self._server is not None:
            self._server.close()
        await self._reset_all()
        current = asyncio.current_task()
        tasks = [task for task in self._tasks if task is not current]
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        if self._server is not None:
            await self._server.wait_closed()
        self._loop.call_soon(self._loop.stop)
