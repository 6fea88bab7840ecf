"""An in-memory zenoh for unit tests: the part of the session API the runtime uses, nothing more.

In the spirit of httpx's MockTransport: small and honest. Sessions opened on one `MemoryZenoh`
hear each other, and themselves, as clients of one router do: a put reaches every subscriber
whose key expression intersects its key (`*` and `**` matched by `zenoh.KeyExpr`, a local
object), a query reaches every matching queryable, liveliness tokens are seen coming (PUT) and
going (DELETE) by liveliness subscribers, with the tokens already up when `history=True`.
Samples carry `.key_expr`, `.payload.to_bytes()` and `.kind`; replies `.ok` (or `.err`). A
publisher's matching status says whether any subscriber's key intersects its key, and its matching
listeners are told each change (and, as zenoh does, the first status when it is True).

Where it differs from zenoh, on purpose, so that a test can reason period by period:
- delivery is immediate, on the caller's thread (a put has reached everyone when it returns);
- a RingChannel or FifoChannel keeps every sample (zenoh does not say a channel's capacity;
  the runtime drains its channels every period);
- a query completes when every queryable it reached has finished with it (`with query:`), or at
  once if it reached none; it never times out (the runtime drops a query at its own deadline).
Anything else the runtime might start to use (another handler kind, a consolidating query)
raises, so that a fake which no longer matches the real thing fails loudly.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

Push = Callable[[Any], None]


@dataclass(frozen=True)
class MemorySample:
    key_expr: zenoh.KeyExpr
    payload: zenoh.ZBytes
    kind: zenoh.SampleKind = field(default_factory=lambda: zenoh.SampleKind.PUT)


@dataclass(frozen=True)
class MemoryReply:
    ok: MemorySample | None
    err: Any = None


class Channel:
    """What a RingChannel or FifoChannel handler becomes: items wait until taken."""

    def __init__(self) -> None:
        self.items: deque[Any] = deque()

    def try_recv(self) -> Any:
        return self.items.popleft() if self.items else None

    def recv(self) -> Any:
        if not self.items:
            raise RuntimeError("recv() on an empty in-memory channel would block forever")
        return self.items.popleft()


def _handler(handler: Any) -> tuple[Push, Channel | None, Callable[[], None] | None]:
    """How to deliver into a handler: (push, the channel if it is one, what to call at its end)."""
    if isinstance(handler, (zenoh.handlers.RingChannel, zenoh.handlers.FifoChannel)):
        channel = Channel()
        return channel.items.append, channel, None
    if isinstance(handler, zenoh.handlers.Callback):
        return handler.callback, None, handler.drop
    if callable(handler):
        return handler, None, None
    raise TypeError(f"the in-memory session does not take a {type(handler).__name__} handler")


class Endpoint:
    """A subscriber or queryable: its key expression, and the handler its items go to."""

    def __init__(
        self, registry: list[Endpoint], key_expr: str, handler: Any, on_change: Callable[[], None] | None = None
    ) -> None:
        self.key_expr = zenoh.KeyExpr(key_expr)
        self.push, self._channel, self._drop = _handler(handler)
        self._registry = registry
        self._on_change = on_change
        """Called after this endpoint is declared and after it is undeclared (a subscriber: matching listeners)."""
        registry.append(self)
        if on_change is not None:
            on_change()

    def try_recv(self) -> Any:
        if self._channel is None:
            raise TypeError("try_recv() on a callback handler")
        return self._channel.try_recv()

    def recv(self) -> Any:
        if self._channel is None:
            raise TypeError("recv() on a callback handler")
        return self._channel.recv()

    def undeclare(self) -> None:
        if self in self._registry:
            self._registry.remove(self)
            if self._drop is not None:
                self._drop()
            if self._on_change is not None:
                self._on_change()


class MemoryQuery:
    """One query as one queryable sees it; replies go straight to the asker's handler."""

    def __init__(
        self, key_expr: zenoh.KeyExpr, pending: PendingGet, parameters: zenoh.Parameters | None = None
    ) -> None:
        self.key_expr = key_expr
        self.selector = key_expr
        self.parameters = zenoh.Parameters("") if parameters is None else parameters
        self._pending = pending
        self._finished = False

    def reply(self, key_expr: str, payload: bytes, **_options: Any) -> None:
        if self._finished:
            raise RuntimeError("reply to a query already finished")
        key = zenoh.KeyExpr(key_expr)
        if not self.key_expr.intersects(key):
            raise ValueError(f"reply on {key} does not match the query {self.key_expr}")
        self._pending.push(MemoryReply(MemorySample(key, zenoh.ZBytes(payload))))

    def drop(self) -> None:
        if not self._finished:
            self._finished = True
            self._pending.finished()

    def __enter__(self) -> MemoryQuery:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.drop()


class PendingGet:
    """A query in flight: complete (its handler's drop called) once every queryable is done."""

    def __init__(self, push: Push, done: Callable[[], None] | None, reached: int) -> None:
        self.push = push
        self._done = done
        self._open = reached
        if reached == 0:
            self._complete()

    def finished(self) -> None:
        self._open -= 1
        if self._open == 0:
            self._complete()

    def _complete(self) -> None:
        if self._done is not None:
            self._done()


@dataclass(frozen=True)
class MemoryMatchingStatus:
    matching: bool


class MatchingListener:
    def __init__(self, publisher: Publisher, handler: Any) -> None:
        self.push, _, _ = _handler(handler)
        self._publisher = publisher
        self.told: bool | None = None

    def tell(self) -> None:
        matching = self._publisher.matching_status.matching
        if matching != (self.told or False):
            self.told = matching
            self.push(MemoryMatchingStatus(matching))

    def undeclare(self) -> None:
        if self in self._publisher._session.network.matching_listeners:
            self._publisher._session.network.matching_listeners.remove(self)


class Publisher:
    def __init__(self, session: MemorySession, key_expr: str) -> None:
        self._session = session
        self.key_expr = zenoh.KeyExpr(key_expr)

    def put(self, payload: bytes, **_options: Any) -> None:
        self._session.put(str(self.key_expr), payload)

    @property
    def matching_status(self) -> MemoryMatchingStatus:
        subscribers = self._session.network.subscribers
        return MemoryMatchingStatus(any(s.key_expr.intersects(self.key_expr) for s in subscribers))

    def declare_matching_listener(self, handler: Any) -> MatchingListener:
        listener = MatchingListener(self, handler)
        self._session.network.matching_listeners.append(listener)
        listener.tell()
        return listener

    def undeclare(self) -> None:
        pass


class Token:
    def __init__(self, session: MemorySession, key_expr: str) -> None:
        self.key_expr = zenoh.KeyExpr(key_expr)
        self._session = session

    def undeclare(self) -> None:
        self._session.network.drop_token(self)


class Liveliness:
    def __init__(self, session: MemorySession) -> None:
        self._session = session

    def declare_token(self, key_expr: str) -> Token:
        token = Token(self._session, key_expr)
        self._session.network.add_token(token)
        return token

    def declare_subscriber(self, key_expr: str, handler: Any, *, history: bool = False) -> Endpoint:
        network = self._session.network
        subscriber = Endpoint(network.liveliness_subscribers, key_expr, handler)
        if history:
            for token in list(network.tokens):
                if subscriber.key_expr.intersects(token.key_expr):
                    subscriber.push(MemorySample(token.key_expr, zenoh.ZBytes(b""), zenoh.SampleKind.PUT))
        return subscriber


class MemorySession:
    """One process's session on the in-memory network."""

    def __init__(self, network: MemoryZenoh) -> None:
        self.network = network
        self.closed = False

    def declare_publisher(self, key_expr: str, **_options: Any) -> Publisher:
        return Publisher(self, key_expr)

    def declare_subscriber(self, key_expr: str, handler: Any, **_options: Any) -> Endpoint:
        return Endpoint(self.network.subscribers, key_expr, handler, self.network.subscribers_changed)

    def declare_queryable(self, key_expr: str, handler: Any, **_options: Any) -> Endpoint:
        return Endpoint(self.network.queryables, key_expr, handler)

    def put(self, key_expr: str, payload: bytes, **_options: Any) -> None:
        if self.closed:
            raise RuntimeError("put on a closed session")
        key = zenoh.KeyExpr(key_expr)
        self.network.puts.append((str(key), bytes(payload)))
        for subscriber in list(self.network.subscribers):
            if subscriber.key_expr.intersects(key):
                subscriber.push(MemorySample(key, zenoh.ZBytes(payload)))

    def get(
        self, selector: str, handler: Any, *, consolidation: Any = None, timeout: float | None = None, **_options: Any
    ) -> Channel | None:
        if consolidation is not zenoh.ConsolidationMode.NONE:
            raise NotImplementedError("the in-memory session answers only queries with ConsolidationMode.NONE")
        push, channel, done = _handler(handler)
        parsed = zenoh.Selector(selector)  # a key expression and, after '?', its parameters
        key = zenoh.KeyExpr(str(parsed.key_expr))
        reached = [q for q in self.network.queryables if q.key_expr.intersects(key)]
        pending = PendingGet(push, done, len(reached))
        for queryable in reached:
            queryable.push(MemoryQuery(key, pending, parsed.parameters))
        return channel

    def liveliness(self) -> Liveliness:
        return Liveliness(self)

    def close(self) -> None:
        """As a process that ends: its liveliness tokens go (the others see them leave)."""
        for token in [t for t in self.network.tokens if t._session is self]:
            token.undeclare()
        self.closed = True

    def __enter__(self) -> MemorySession:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


class MemoryZenoh:
    """The network (one router) that in-memory sessions share; keeps every put for tests to read."""

    def __init__(self) -> None:
        self.subscribers: list[Endpoint] = []
        self.queryables: list[Endpoint] = []
        self.liveliness_subscribers: list[Endpoint] = []
        self.tokens: list[Token] = []
        self.matching_listeners: list[MatchingListener] = []
        self.puts: list[tuple[str, bytes]] = []
        """Every (key, payload) put on this network, in order."""

    def subscribers_changed(self) -> None:
        for listener in list(self.matching_listeners):
            listener.tell()

    def session(self) -> MemorySession:
        return MemorySession(self)

    def add_token(self, token: Token) -> None:
        self.tokens.append(token)
        self._liveliness(token.key_expr, zenoh.SampleKind.PUT)

    def drop_token(self, token: Token) -> None:
        if token in self.tokens:
            self.tokens.remove(token)
            self._liveliness(token.key_expr, zenoh.SampleKind.DELETE)

    def _liveliness(self, key: zenoh.KeyExpr, kind: zenoh.SampleKind) -> None:
        for subscriber in list(self.liveliness_subscribers):
            if subscriber.key_expr.intersects(key):
                subscriber.push(MemorySample(key, zenoh.ZBytes(b""), kind))

    def observe(self, key_expr: str) -> None:
        """Subscribe as a viewer would, keeping nothing: publishers whose key matches are heard (a robot's
        reference goes out only while someone subscribes to it); `published` reads what they put."""
        self.session().declare_subscriber(key_expr, lambda _sample: None)

    def published(self, key_expr: str) -> list[bytes]:
        """The payloads put on keys matching `key_expr`, oldest first."""
        wanted = zenoh.KeyExpr(key_expr)
        return [payload for key, payload in self.puts if wanted.intersects(zenoh.KeyExpr(key))]
