"""Byte relays between a SITL rover's TCP port and the links a real rover's computer uses: a
pseudo-terminal pair standing for a serial cable, and UDP as mavlink-router or MAVProxy forward
it. Each relay is a thread copying bytes both ways until `close()`; nothing is parsed."""

from __future__ import annotations

import os
import select
import socket
import threading
import tty


class _Relay:
    """Copies between the rover's TCP socket and one local endpoint, from a thread of its own."""

    def __init__(self, rover_port: int) -> None:
        self.rover = socket.create_connection(("127.0.0.1", rover_port), timeout=5.0)
        self.rover.setblocking(False)
        self.to_rover_bytes = 0
        self.from_rover_bytes = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=type(self).__name__, daemon=True)

    def start(self) -> _Relay:
        self._thread.start()
        return self

    def _local_fd(self) -> int:
        raise NotImplementedError

    def _read_local(self) -> bytes:
        raise NotImplementedError

    def _write_local(self, data: bytes) -> None:
        raise NotImplementedError

    def _run(self) -> None:
        local = self._local_fd()
        while not self._stop.is_set():
            ready, _, _ = select.select([self.rover, local], [], [], 0.1)
            try:
                if self.rover in ready:
                    data = self.rover.recv(65536)
                    if not data:
                        return
                    self.from_rover_bytes += len(data)
                    self._write_local(data)
                if local in ready:
                    data = self._read_local()
                    if data:
                        self.to_rover_bytes += len(data)
                        self.rover.sendall(data)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                return

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.rover.close()


class PtyRelay(_Relay):
    """A serial line: the bridge opens `device` (the pty's slave side), the relay holds the master."""

    def __init__(self, rover_port: int) -> None:
        super().__init__(rover_port)
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no line discipline: bytes pass as on a cable
        self.device = os.ttyname(self._slave)

    def _local_fd(self) -> int:
        return self._master

    def _read_local(self) -> bytes:
        return os.read(self._master, 65536)

    def _write_local(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            written = os.write(self._master, view)
            view = view[written:]

    def close(self) -> None:
        super().close()
        os.close(self._master)
        os.close(self._slave)


class UdpRelay(_Relay):
    """UDP on loopback. `udpin`: the bridge listens on `bridge_port` and the relay sends to it (as
    mavlink-router's `udpout` endpoint does); `udpout`: the bridge sends to `port`, the relay
    answers whoever sent last (as MAVProxy's `--out` is heard)."""

    def __init__(self, rover_port: int, bridge_port: int | None = None) -> None:
        super().__init__(rover_port)
        self.socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.socket.bind(("127.0.0.1", 0))
        self.socket.setblocking(False)
        self.port = self.socket.getsockname()[1]
        self._peer: tuple[str, int] | None = None if bridge_port is None else ("127.0.0.1", bridge_port)

    def _local_fd(self) -> int:
        return self.socket.fileno()

    def _read_local(self) -> bytes:
        data, peer = self.socket.recvfrom(65536)
        self._peer = peer
        return data

    def _write_local(self, data: bytes) -> None:
        if self._peer is None:
            return  # nobody to send to until the bridge speaks
        try:
            self.socket.sendto(data, self._peer)
        except ConnectionRefusedError:  # the bridge's socket is not open yet
            pass

    def close(self) -> None:
        super().close()
        self.socket.close()
