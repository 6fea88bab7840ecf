"""A connect that reaches itself counts as refused, and leaves the port free for the server."""

from __future__ import annotations

import socket

import pytest
from loopback_ports import bindable, free_tcp_port

from fleet.contract.tcp import accepts, connect, refuse_itself


def _connected_to_itself(port: int) -> socket.socket:
    """A socket connected to itself, as the kernel makes one when a connect to an unserved port of the
    ephemeral range picks that port as its source: here bound to it first, so it happens every time."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", port))
    sock.connect(("127.0.0.1", port))
    assert sock.getsockname() == sock.getpeername()
    return sock


def test_a_socket_connected_to_itself_is_refused_and_its_port_is_free_at_once() -> None:
    port = free_tcp_port()
    with pytest.raises(ConnectionRefusedError, match=f"127.0.0.1:{port}"):
        refuse_itself(_connected_to_itself(port))
    assert bindable(port), "the reset should leave no TIME_WAIT on the port"


def test_closed_the_usual_way_a_socket_connected_to_itself_keeps_its_port_from_a_server() -> None:
    """Why `refuse_itself` resets: this is what a plain probe did to a SITL rover starting on that port."""
    port = free_tcp_port()
    _connected_to_itself(port).close()
    assert not bindable(port)


def test_a_listening_server_accepts_and_connect_reaches_it() -> None:
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen(1)
        address = server.getsockname()
        assert accepts(address)
        with connect(address, 1.0) as sock:
            assert sock.getpeername() == address


def test_nothing_listening_is_refused() -> None:
    port = free_tcp_port()
    assert not accepts(("127.0.0.1", port))
    with pytest.raises(ConnectionRefusedError):
        connect(("127.0.0.1", port), 1.0)
