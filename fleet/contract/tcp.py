"""TCP connections between our processes on one host, which never connect a socket to itself.

A connect to a port in the kernel's ephemeral range (Linux: `net.ipv4.ip_local_port_range`,
32768-60999 by default) on which nothing listens yet can succeed: the kernel may pick that very
port as the source, and the socket connects to itself (TCP simultaneous open). Whoever polls a
server that is still starting (the launcher waiting for a SITL rover, the bridge reconnecting,
a test) then believes the server is up, and the port stays taken: the server's own bind fails with
"Address already in use", for a minute if the socket is closed the normal way (TIME_WAIT).
Measured here: about one connect in 14 000-28 000 to an even port of that range with nothing
listening connects to itself.

`connect` therefore treats a socket connected to itself as refused, and closes it with a reset
(SO_LINGER 0) so that the port is free again at once. Ports outside the ephemeral range (the
defaults: a router on 7447, rovers from 5760) never meet this.
"""

from __future__ import annotations

import socket
import struct


def connect(address: tuple[str, int], timeout_s: float) -> socket.socket:
    """A TCP connection to `address` within `timeout_s`; ConnectionRefusedError if the kernel
    connected the socket to itself, OSError as socket.create_connection otherwise."""
    return refuse_itself(socket.create_connection(address, timeout=timeout_s))


def refuse_itself(sock: socket.socket) -> socket.socket:
    """`sock`, a connected socket, unless it is connected to itself: then it is reset, which frees
    its port at once, and ConnectionRefusedError says so."""
    try:
        here, there = sock.getsockname(), sock.getpeername()
    except OSError:
        sock.close()
        raise
    if here == there:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        sock.close()
        raise ConnectionRefusedError(f"nothing listens on {there[0]}:{there[1]} (the connect reached itself)")
    return sock


def accepts(address: tuple[str, int], timeout_s: float = 0.5) -> bool:
    """Whether something other than this connect accepts TCP connections at `address`."""
    try:
        connect(address, timeout_s).close()
    except OSError:
        return False
    return True
