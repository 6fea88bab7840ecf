"""Whether a router answers: probed where agents will connect, not only at `[zenoh] router`."""

from __future__ import annotations

import socket
from collections.abc import Iterator
from contextlib import contextmanager

from loopback_ports import free_tcp_port

from fleet.config import ZenohTable
from fleet.runtime.zenoh_session import reachable


@contextmanager
def _listening() -> Iterator[int]:
    """A TCP socket accepting connections on a free loopback port: a router, as far as a probe can tell."""
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen(4)
        yield int(server.getsockname()[1])


def test_a_router_in_the_connect_list_is_reachable_though_router_names_another_port() -> None:
    with _listening() as port:
        table = ZenohTable(
            router=f"tcp/127.0.0.1:{free_tcp_port()}",
            connect=[f"tcp/127.0.0.1:{free_tcp_port()}", f"tcp/127.0.0.1:{port}"],
        )
        assert reachable(table)


def test_router_alone_is_probed_without_a_connect_list() -> None:
    with _listening() as port:
        assert reachable(ZenohTable(router=f"tcp/127.0.0.1:{port}"))


def test_a_router_not_in_the_connect_list_does_not_count() -> None:
    """Agents connect to `connect` only: a router answering at `router` is of no use to them."""
    with _listening() as port:
        table = ZenohTable(router=f"tcp/127.0.0.1:{port}", connect=[f"tcp/127.0.0.1:{free_tcp_port()}"])
        assert not reachable(table)


def test_nothing_listening_is_unreachable() -> None:
    assert not reachable(ZenohTable(router=f"tcp/127.0.0.1:{free_tcp_port()}"), timeout_s=0.2)
