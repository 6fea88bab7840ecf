"""The SITL rover's socket side: one TCP port, any number of MAVLink 2 clients at once.

A single-threaded selector loop accepts clients (a bridge and a ground station, say), each with
its own pymavlink encoder/decoder, telemetry schedule and delay line; the signing state is the
vehicle's (`sim.signing_state`), one for every client, as in ArduPilot: a signed frame replayed on
any connection is refused. With a key, a client hears nothing until it has sent a validly signed
frame. What the messages mean is the handler's business (`sim.dispatch`); this module moves
bytes, signs them, and injects the link faults (loss and latency).
"""

from __future__ import annotations

import hashlib
import logging
import selectors
import socket
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any, Protocol

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim.faults import DelayLine, Faults
from sim.signing_state import SigningState
from sim.streams import MessageSchedule

log = logging.getLogger("sim.endpoint")

HOST = "127.0.0.1"
COMPONENT_ID = mavlink.MAV_COMP_ID_AUTOPILOT1
SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01, the origin of MAVLink 2 signing timestamps
MAX_BACKLOG_BYTES = 1 << 20
"""A client that lets this much pile up unread is dropped rather than allowed to stall the rover."""
MAX_WAIT_S = 0.05
NEW_STREAM_WINDOW = 6000 * 1000
"""A stream never seen is accepted if at most 60 s (in 10 µs units) older than the vehicle's time."""


def signing_timestamp(unix_s: float) -> int:
    """MAVLink 2 signing time: 10 µs units since 2015-01-01."""
    return max(0, int((unix_s - SIGNING_EPOCH_UNIX_S) * 100_000))


class _VehicleMavlink(mavlink.MAVLink):  # type: ignore[misc]
    """pymavlink's codec with ArduPilot's order of signature checks: the signature first, then the
    timestamp against the vehicle's shared stream table, which only a valid frame advances
    (pymavlink's own check records a stream's timestamp before the signature is verified)."""

    state: SigningState

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        key = self.signing.secret_key
        if key is None:
            return False
        digest = hashlib.sha256(key + bytes(msgbuf[:-6])).digest()[:6]
        if digest != bytes(msgbuf[-6:]):
            return False
        low, high = self.mav_sign_unpacker.unpack(msgbuf[-12:-6])
        timestamp = low + (high << 32)
        stream = (msgbuf[-13], srcSystem, srcComponent)
        last = self.state.streams.get(stream)
        if last is not None and timestamp <= last:
            return False  # a replay, or an old frame, on whichever connection it arrives
        if last is None and timestamp + NEW_STREAM_WINDOW < self.state.newest():
            return False
        self.state.streams[stream] = timestamp
        self.state.timestamp = max(self.state.timestamp, timestamp)
        self.signing.timestamp = max(self.signing.timestamp, timestamp)
        return True


class _Outbox:
    """The file pymavlink writes encoded messages to; the endpoint takes them one by one."""

    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, data: bytes) -> None:
        self.frames.append(bytes(data))


class Client:
    """One client connection: decoder, encoder, telemetry schedule, delay line and unsent bytes."""

    def __init__(
        self,
        sock: socket.socket,
        peer: str,
        link_id: int,
        system_id: int,
        schedule: MessageSchedule,
        latency_s: float,
        signing_state: SigningState,
    ) -> None:
        self.sock = sock
        self.peer = peer
        self.link_id = link_id
        self.outbox = _Outbox()
        self.mav = _VehicleMavlink(self.outbox, srcSystem=system_id, srcComponent=COMPONENT_ID)
        self.mav.state = signing_state
        self.mav.robust_parsing = True
        self.authenticated = False
        """It has sent a validly signed frame; with a key, nothing is sent to a client before."""
        self.schedule = schedule
        self.delay: DelayLine[bytes] = DelayLine(latency_s)
        self.pending = bytearray()
        self.rejected = 0
        self.closed = False


class Handler(Protocol):
    """What the endpoint's loop drives: the rover's side of every conversation."""

    def connected(self, client: Client, now_s: float) -> None:
        """A new client, already in `Endpoint.clients`."""

    def received(self, client: Client, message: Any, now_s: float) -> None:
        """A message that decoded, passed the signature check and was not lost."""

    def tick(self, now_s: float) -> None:
        """Once a loop: physics up to now and whatever telemetry is due."""


class Endpoint:
    """The rover's TCP port and its clients. `serve(stop, handler)` runs until `stop` is set."""

    def __init__(
        self,
        name: str,
        port: int,
        system_id: int,
        rates_s: Mapping[int, float | None],
        faults: Faults,
        signing_key: bytes | None = None,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
        signing_state: SigningState | None = None,
    ) -> None:
        self.name = name
        self.port = port
        self.system_id = system_id
        self.rates_s = dict(rates_s)
        self.faults = faults
        self.signing_key = signing_key
        self.clock = clock
        self.wall_clock = wall_clock
        self.signing_state = signing_state if signing_state is not None else SigningState(None)
        self.clients: list[Client] = []
        self._next_link_id = 0
        self._selector = selectors.DefaultSelector()
        self._server: socket.socket | None = None

    # ----- the loop -----------------------------------------------------------------------------
    def bind(self) -> None:
        server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            server.bind((HOST, self.port))
        except OSError as error:
            server.close()
            raise OSError(f"rover {self.name}: cannot listen on {HOST}:{self.port}: {error.strerror}") from None
        server.listen(8)
        server.setblocking(False)
        self._server = server
        self._selector.register(server, selectors.EVENT_READ, None)

    def serve(self, stop: threading.Event, handler: Handler) -> None:
        if self._server is None:
            self.bind()
        try:
            while not stop.is_set():
                now = self.clock()
                wait_s = min(MAX_WAIT_S, max(0.0, self._next_wake_s() - now))
                for key, events in self._selector.select(wait_s):
                    if key.data is None:
                        self._accept(handler)
                        continue
                    client: Client = key.data
                    if events & selectors.EVENT_READ:
                        self._read(client, handler)
                    if events & selectors.EVENT_WRITE and not client.closed:
                        self._write(client)
                self.tick(self.clock(), handler)
        finally:
            self.close()

    def tick(self, now_s: float, handler: Handler) -> None:
        """The handler's tick, then every delay line's frames that are due go out."""
        handler.tick(now_s)
        for client in list(self.clients):
            self._release(client, now_s)
        self.signing_state.save(now_s)

    def close(self) -> None:
        for client in list(self.clients):
            self._drop(client, "rover stopping")
        self.signing_state.save(self.clock(), force=True)
        if self._server is not None:
            self._selector.unregister(self._server)
            self._server.close()
            self._server = None
        self._selector.close()

    def _next_wake_s(self) -> float:
        times = [self.clock() + MAX_WAIT_S]
        for client in self.clients:
            for t in (client.schedule.next_due_s(), client.delay.next_release_s()):
                if t is not None:
                    times.append(t)
        return min(times)

    # ----- sockets ------------------------------------------------------------------------------
    def _accept(self, handler: Handler) -> None:
        if self._server is None:
            return
        try:
            sock, address = self._server.accept()
        except BlockingIOError:
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        now = self.clock()
        client = Client(
            sock,
            f"{address[0]}:{address[1]}",
            self._next_link_id,
            self.system_id,
            MessageSchedule(self.rates_s, now),
            self.faults.settings.latency_s,
            self.signing_state,
        )
        self._next_link_id = (self._next_link_id + 1) % 256
        self._apply_signing(client)
        self.clients.append(client)
        self._selector.register(sock, selectors.EVENT_READ, client)
        log.info("client %s connected (%d linked)", client.peer, len(self.clients))
        handler.connected(client, self.clock())

    def _read(self, client: Client, handler: Handler) -> None:
        try:
            data = client.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as error:
            self._drop(client, str(error))
            return
        if not data:
            self._drop(client, "disconnected")
            return
        now = self.clock()
        try:
            messages = client.mav.parse_buffer(data) or []
        except mavlink.MAVError as error:  # robust parsing reports most problems as bad data instead
            log.debug("client %s: undecodable bytes: %s", client.peer, error)
            return
        for message in messages:
            if message.get_type() == "BAD_DATA":
                if "signature" in str(getattr(message, "reason", "")).lower():
                    client.rejected += 1
                    log.debug("client %s: refused a message without a valid signature", client.peer)
                continue
            if self.faults.lose_incoming():
                continue
            if self.signing_key is not None and message.get_signed() and not client.authenticated:
                client.authenticated = True
                log.info("client %s signs with the vehicle's key", client.peer)
                handler.connected(client, now)  # its first heartbeat, now that it may hear one
            handler.received(client, message, now)

    def send(self, client: Client, message: Any, now_s: float) -> None:
        """Encode (and sign) `message` for `client`; it leaves through the client's delay line."""
        if client.closed or (self.signing_key is not None and not client.authenticated):
            return
        signing = client.mav.signing
        if signing.sign_outgoing:
            state = self.signing_state
            signing.timestamp = max(signing.timestamp, state.timestamp, signing_timestamp(self.wall_clock()))
            client.mav.send(message)
            state.timestamp = max(state.timestamp, signing.timestamp)
        else:
            client.mav.send(message)
        for frame in client.outbox.frames:
            if not self.faults.lose_outgoing():
                client.delay.put(frame, now_s)
        client.outbox.frames.clear()
        if client.delay.latency_s == 0.0:
            self._release(client, now_s)

    def _release(self, client: Client, now_s: float) -> None:
        for frame in client.delay.ready(now_s):
            client.pending += frame
        if client.pending:
            self._write(client)

    def _write(self, client: Client) -> None:
        if client.closed:
            return
        try:
            sent = client.sock.send(client.pending)
        except (BlockingIOError, InterruptedError):
            sent = 0
        except OSError as error:
            self._drop(client, str(error))
            return
        del client.pending[:sent]
        if len(client.pending) > MAX_BACKLOG_BYTES:
            self._drop(client, "not reading its telemetry")
            return
        events = selectors.EVENT_READ | (selectors.EVENT_WRITE if client.pending else 0)
        self._selector.modify(client.sock, events, client)

    def _drop(self, client: Client, why: str) -> None:
        if client.closed:
            return
        client.closed = True
        try:
            self._selector.unregister(client.sock)
        except (KeyError, ValueError):
            pass
        client.sock.close()
        self.clients.remove(client)
        log.info("client %s gone (%s); %d linked", client.peer, why, len(self.clients))

    # ----- signing ------------------------------------------------------------------------------
    def set_signing_key(self, key: bytes | None, initial_timestamp: int = 0) -> None:
        """Sign with `key` from now on (None: sign nothing, take unsigned) on every client."""
        self.signing_key = key
        if key is not None:
            self.signing_state.timestamp = max(self.signing_state.timestamp, initial_timestamp)
        for client in self.clients:
            client.authenticated = False  # each proves the new key before it hears anything
            self._apply_signing(client)
        log.info("signing %s", "off" if key is None else "on with a new key")

    def _apply_signing(self, client: Client) -> None:
        signing = client.mav.signing
        if self.signing_key is None:
            signing.secret_key = None
            signing.sign_outgoing = False
            signing.allow_unsigned_callback = None
            return
        signing.secret_key = self.signing_key
        signing.sign_outgoing = True
        signing.link_id = client.link_id
        signing.timestamp = max(signing.timestamp, self.signing_state.newest(), signing_timestamp(self.wall_clock()))
        # like ArduPilot, only RADIO_STATUS (from a radio, which cannot sign) passes unsigned
        signing.allow_unsigned_callback = lambda _mav, msg_id: msg_id == mavlink.MAVLINK_MSG_ID_RADIO_STATUS
