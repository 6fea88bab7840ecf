"""A zenoh router session of a test's own, on a free loopback port, scouting off: for unit tests
that need a real zenoh session without starting a `fleet router` process."""

from __future__ import annotations

import json
import socket

import zenoh


def local_router() -> zenoh.Session:
    """A router-mode session listening on 127.0.0.1 (clients of it connect to its endpoint)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps("router"))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    return zenoh.open(config)
