"""The in-memory zenoh behaves as a real session does, for the calls the runtime makes.

The same scenario runs on a real zenoh session (a router on loopback, as in test_zenoh_replies)
and on the fake; what a subscriber, a liveliness subscriber and a query see must agree.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import zenoh
from local_zenoh import local_client, local_router
from loopback_ports import free_tcp_port
from memory_zenoh import MemoryZenoh

from fleet.runtime.zenoh_session import get_all


def eventually(done: Callable[[], bool], timeout_s: float = 3.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not done() and time.monotonic() < deadline:
        time.sleep(0.01)


def scenario(session: Any) -> dict[str, Any]:
    """What the runtime relies on: wildcards, channels, liveliness with history, complete queries."""
    seen: dict[str, Any] = {"alive": []}
    commands = session.declare_subscriber("f/a/formation/*", zenoh.handlers.FifoChannel(16))
    everything = session.declare_subscriber("f/a/**", zenoh.handlers.RingChannel(16))
    token = session.liveliness().declare_token("f/a/alive/1/0/1")

    def on_alive(sample: Any) -> None:
        seen["alive"].append((str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

    watcher = session.liveliness().declare_subscriber("f/a/alive/**", on_alive, history=True)
    session.put("f/a/formation/1", b"one")
    session.declare_publisher("f/a/pose/1/0/1").put(b"pose")
    session.put("f/b/formation/1", b"another fleet")
    queryable = session.declare_queryable("f/a/formation/*", zenoh.handlers.RingChannel(4))
    replies = get_all(session, "f/a/formation/*", 2.0)
    eventually(lambda: len(seen["alive"]) == 1)
    token.undeclare()
    eventually(lambda: len(seen["alive"]) == 2)
    query = None
    for _ in range(300):
        if (query := queryable.try_recv()) is not None:
            break
        time.sleep(0.01)
    assert query is not None, "the query reached the queryable"
    with query:
        seen["query_matches_2"] = query.key_expr.intersects("f/a/formation/2")
        query.reply("f/a/formation/2", b"two")
    eventually(lambda: replies.complete)
    seen["replies"] = [(str(r.ok.key_expr), r.ok.payload.to_bytes()) for r in replies.take() if r.ok is not None]
    seen["complete"] = replies.complete
    eventually(lambda: False, 0.2)  # let the real session deliver the puts

    def drained(subscriber: Any) -> list[tuple[str, bytes]]:
        items = []
        while (sample := subscriber.try_recv()) is not None:
            items.append((str(sample.key_expr), sample.payload.to_bytes()))
        return items

    seen["commands"] = drained(commands)
    seen["everything"] = drained(everything)
    for declared in (commands, everything, watcher, queryable):
        declared.undeclare()
    return seen


def test_the_fake_sees_what_a_real_session_sees() -> None:
    with local_router() as session:
        real = scenario(session)
    fake = scenario(MemoryZenoh().session())
    assert real == fake
    assert fake == {
        "alive": [("f/a/alive/1/0/1", True), ("f/a/alive/1/0/1", False)],
        "query_matches_2": True,
        "replies": [("f/a/formation/2", b"two")],
        "complete": True,
        "commands": [("f/a/formation/1", b"one")],
        "everything": [("f/a/formation/1", b"one"), ("f/a/pose/1/0/1", b"pose")],
    }


def test_sessions_of_one_network_hear_each_other_and_a_closed_one_leaves() -> None:
    network = MemoryZenoh()
    robot, tool = network.session(), network.session()
    robot.liveliness().declare_token("f/a/alive/0/0/0")
    changes: list[tuple[str, bool]] = []
    tool.liveliness().declare_subscriber(
        "f/a/alive/**", lambda s: changes.append((str(s.key_expr), s.kind == zenoh.SampleKind.PUT)), history=True
    )
    heard = tool.declare_subscriber("f/a/pose/*/*/*", zenoh.handlers.RingChannel(4))
    robot.put("f/a/pose/0/0/0", b"p")
    assert heard.try_recv().payload.to_bytes() == b"p" and heard.try_recv() is None
    nobody = get_all(tool, "f/a/mission", 1.0)
    assert nobody.complete and nobody.take() == [], "a query no queryable matches completes at once"
    robot.close()
    assert changes == [("f/a/alive/0/0/0", True), ("f/a/alive/0/0/0", False)]


def matching_scenario(robot: Any, viewer: Any) -> dict[str, Any]:
    """What a robot's reference publisher is told as a viewer (another process) subscribes and leaves."""
    publisher = robot.declare_publisher("f/a/reference/2/1/1")
    told: list[bool] = []
    listener = publisher.declare_matching_listener(
        zenoh.handlers.Callback(lambda status: told.append(status.matching), indirect=False)
    )
    eventually(lambda: False, 0.2)
    seen: dict[str, Any] = {"alone": (publisher.matching_status.matching, list(told))}
    other = viewer.declare_subscriber("f/a/pose/**", zenoh.handlers.RingChannel(4))
    eventually(lambda: False, 0.2)
    seen["another_key"] = (publisher.matching_status.matching, list(told))
    subscriber = viewer.declare_subscriber("f/a/reference/**", zenoh.handlers.RingChannel(4))
    eventually(lambda: told == [True])
    seen["subscribed"] = (publisher.matching_status.matching, list(told))
    subscriber.undeclare()
    eventually(lambda: told == [True, False])
    seen["left"] = (publisher.matching_status.matching, list(told))
    for declared in (listener, other):
        declared.undeclare()
    return seen


def test_a_publisher_is_told_who_matches_as_a_real_one_is() -> None:
    port = free_tcp_port()
    with local_router(port), local_client(port) as robot, local_client(port) as viewer:
        real = matching_scenario(robot, viewer)
    network = MemoryZenoh()
    fake = matching_scenario(network.session(), network.session())
    assert real == fake
    assert fake == {
        "alone": (False, []),
        "another_key": (False, []),
        "subscribed": (True, [True]),
        "left": (False, [True, False]),
    }
