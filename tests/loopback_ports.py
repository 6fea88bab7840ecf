"""Free TCP ports on loopback for the servers a test starts, drawn below the kernel's ephemeral range.

A port the kernel may hand out as a connection's source (Linux: `net.ipv4.ip_local_port_range`)
is one that a client polling a server still starting can connect to itself on, which takes the
port from the server (see `fleet.contract.tcp`). Ports drawn here are never picked as a source.
"""

from __future__ import annotations

import random
import socket
from pathlib import Path

LOWEST_PORT = 10000


def ephemeral_low() -> int:
    """The first port of the kernel's ephemeral range (32768 where /proc does not say)."""
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


def bindable(port: int) -> bool:
    """Whether a socket can bind 127.0.0.1:`port` now (nothing bound there, no TIME_WAIT)."""
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_tcp_port(count: int = 1, step: int = 10) -> int:
    """A port free on 127.0.0.1, or with `count` > 1 a base with base + step·k free for k < count,
    all below the ephemeral range."""
    top = ephemeral_low() - step * (count - 1)
    if top <= LOWEST_PORT:
        raise AssertionError(f"the ephemeral range starts at {ephemeral_low()}: no room below it for {count} ports")
    for _ in range(200):
        base = random.randrange(LOWEST_PORT, top)
        if all(bindable(base + step * k) for k in range(count)):
            return base
    raise AssertionError(f"no {count} free ports {step} apart on loopback below {ephemeral_low()}")
