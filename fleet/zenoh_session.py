"""The one place that builds zenoh configuration and opens sessions.

Agents and tools are clients of a router (see `../shared/notes/zenoh.md`: peers behind a router
do not hear each other, clients do). Multicast scouting is always off; the link lease is short
so that a frozen process or a cut link is noticed within about a second.
"""

from __future__ import annotations

import json
import logging
import socket
import time

import zenoh

from fleet.config import ZenohTable

LEASE_MS = 1000
log = logging.getLogger(__name__)


class RouterUnreachable(RuntimeError):
    """No router answered at any of the configured endpoints in time."""


def build_config(table: ZenohTable, mode: str = "client") -> zenoh.Config:
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    config.insert_json5("transport/link/tx/lease", str(LEASE_MS))
    if mode == "router":
        config.insert_json5("listen/endpoints", json.dumps([table.router]))
        config.insert_json5("connect/endpoints", json.dumps([e for e in table.endpoints() if e != table.router]))
    else:
        config.insert_json5("connect/endpoints", json.dumps(table.endpoints()))
        config.insert_json5("listen/endpoints", "[]")
    return config


def open_session(table: ZenohTable, wait_s: float = 10.0, mode: str = "client") -> zenoh.Session:
    """Open a session, retrying while no router answers, for at most `wait_s` seconds."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            return zenoh.open(build_config(table, mode))
        except zenoh.ZError as error:
            if time.monotonic() >= deadline:
                raise RouterUnreachable(
                    f"no zenoh router at {', '.join(table.endpoints())} after {wait_s:g} s "
                    f"(start one with `fleet router CONFIG`): {str(error).split(' at ')[0]}"
                ) from None
            time.sleep(0.2)


def reachable(table: ZenohTable, timeout_s: float = 0.5) -> bool:
    """Whether a router answers at the configured endpoint (a plain TCP connect, no session)."""
    endpoint = table.router
    _, _, address = endpoint.partition("/")
    host, _, port = address.rpartition(":")
    try:
        with socket.create_connection((host.strip("[]"), int(port.split("#")[0])), timeout=timeout_s):
            return True
    except (OSError, ValueError):
        return False


def get_all(session: zenoh.Session, selector: str, timeout_s: float) -> zenoh.handlers.Handler[zenoh.Reply]:
    """A query that keeps every reply. zenoh's default consolidation keeps one reply per key,
    which would drop all but one of the commands that agents hold for the same level."""
    return session.get(selector, consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout_s)
