"""A zenoh router session of a test's own, on a free loopback port, scouting off: for unit tests
that need a real zenoh session without starting a `fleet router` process (and a client of it, when
what is tested runs on zenoh's receiving threads)."""

from __future__ import annotations

import json

import zenoh
from loopback_ports import free_tcp_port


def local_router(port: int | None = None) -> zenoh.Session:
    """A router-mode session listening on 127.0.0.1 (clients of it connect to its endpoint)."""
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps("router"))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port or free_tcp_port()}"]))
    return zenoh.open(config)


def local_client(port: int) -> zenoh.Session:
    """A client session of the router listening on 127.0.0.1:`port`."""
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps("client"))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    return zenoh.open(config)
