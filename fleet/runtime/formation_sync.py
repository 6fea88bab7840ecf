"""What a robot's link hears and answers of the formation and the fleet's start, and its syncs.

Formation commands go into the formation book, the fleet's start into `mission_t0`; queries for
the commands held and for the mission are answered. These seldom come: they wait in `Mailbox`es,
looked into only in a period when one of them took something. The formation (and, until the fleet
has started, the mission) is asked for again now and then (`StatusPacing` says when), so a robot
that missed a command or the start learns it.

The formation sync asks with the digest of its own book (`formation/*?digest=<hex>`): a robot whose
book has the same digest has nothing to teach and does not answer, so a fleet in agreement costs one
query per robot, not one answer per pair. A query without a digest (an operator's) is answered in
full as ever. In a host, one link (`serve_books`) answers and asks for all the host's robots, and
what it learns goes into each of their books.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any, Generic, TypeVar

import zenoh

from fleet.contract.bridge import Clock
from fleet.contract.keys import Keys
from fleet.contract.wire import FormationMsg, Mission, WireError, decode, encode
from fleet.runtime.commands import CommandRejected, FormationBook
from fleet.runtime.zenoh_session import Replies, get_all

log = logging.getLogger("fleet.runtime.link")

QUERY_TIMEOUT_S = 1.0
REPLIES_PER_PERIOD = 32
"""Query replies taken per period at most: a flood of replies waits (and expires), the loop keeps its period."""
SYNC_DIGEST = "digest"
"""The sync query's selector parameter: the asker's `FormationBook.digest()`."""

T = TypeVar("T")


class News:
    """Whether any of a link's mailboxes took something since the loop last looked."""

    __slots__ = ("up",)

    def __init__(self) -> None:
        self.up = False


class Mailbox(Generic[T]):
    """What a key that seldom speaks brings (formation commands, the mission, queries for them), kept by a
    callback on zenoh's thread in a bounded deque (the oldest gives way, as in a ring channel) and flagged
    in `news`, which a link's mailboxes share: the loop looks into them only in a period when something
    came. Polling a channel costs a call into zenoh each period, on the cold caches an agent's period
    starts on (docs/benchmarks.md), for each channel; an idle mailbox costs nothing."""

    def __init__(self, news: News, size: int) -> None:
        self._news = news
        self._items: deque[T] = deque(maxlen=size)

    def __call__(self, item: T) -> None:
        self._items.append(item)
        self._news.up = True  # after the append: the loop clears the flag before it takes

    def try_recv(self) -> T | None:
        """The oldest item waiting, or None."""
        return self._items.popleft() if self._items else None


def _callback(mailbox: Mailbox[Any]) -> zenoh.handlers.Callback[Any]:
    """A handler that hands each arrival to `mailbox` on zenoh's own thread (no Python thread of its own)."""
    return zenoh.handlers.Callback(mailbox, indirect=False)


class FormationSync:
    """One robot's formation commands and fleet start on `session`: heard, answered and asked for."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        book: FormationBook,
        is_leader: bool,
        monotonic: Clock,
        reject: Callable[[str, Exception, float], None],
    ) -> None:
        self.session, self.keys, self.book = session, keys, book
        self.is_leader = is_leader
        self.monotonic = monotonic
        self._reject = reject
        self.mission_t0: float | None = None
        """When the leader set off: announced by the leader itself, heard by everyone else."""
        self.books: Sequence[FormationBook] = [book]
        """The books what this robot's sync learns goes into (a host: all of its robots')."""
        self.news = News()
        self._formations: Mailbox[zenoh.Sample] | None = None
        self._missions: Mailbox[zenoh.Sample] | None = None
        self._formation_queries: Mailbox[zenoh.Query] | None = None
        self._mission_queries: Mailbox[zenoh.Query] | None = None
        self._subs: list[Any] = []
        self._pending_replies: list[tuple[float, Replies]] = []
        self._mission_asked: Replies | None = None
        self._synced_digest = ""

    # ----- set-up ---------------------------------------------------------------------------
    def declare(self, hears: bool, syncs: bool) -> None:
        """Commands, the mission and the queries for them wait in mailboxes, bounded as rings: a full
        FifoChannel would block whoever delivers, which can be this loop itself in a host (see `Replies`);
        a dropped query ends unanswered by this robot, and the asker has every other robot's answer and
        asks again. `hears`: subscribe (a vectorised host hears for its robots); `syncs`: answer and ask."""
        s, k = self.session, self.keys
        if hears:
            self._formations = Mailbox[zenoh.Sample](self.news, 256)
            self._subs.append(s.declare_subscriber(k.every_formation, _callback(self._formations)))
        if syncs:
            self._formation_queries = Mailbox[zenoh.Query](self.news, 64)
            self._subs.append(s.declare_queryable(k.every_formation, _callback(self._formation_queries)))
        if self.is_leader or hears:  # every robot that knows the start tells a leader that restarted
            self._mission_queries = Mailbox[zenoh.Query](self.news, 64)
            self._subs.append(s.declare_queryable(k.mission, _callback(self._mission_queries)))
        if not self.is_leader and hears:
            self._missions = Mailbox[zenoh.Sample](self.news, 4)
            self._subs.append(s.declare_subscriber(k.mission, _callback(self._missions)))

    @property
    def replies_pending(self) -> bool:
        return bool(self._pending_replies)

    # ----- asking ---------------------------------------------------------------------------
    def sync(self) -> bool:
        """Ask for every level's commands, saying what this robot holds: whoever holds the same stays quiet.
        True when the book changed since the last sync (the interval then starts again)."""
        digest = self.book.digest()
        changed = digest != self._synced_digest
        self._synced_digest = digest
        self._query(f"{self.keys.every_formation}?{SYNC_DIGEST}={digest}")
        return changed

    def ask_mission(self) -> None:
        self._mission_asked = self._query(self.keys.mission)

    @property
    def mission_asked(self) -> bool:
        """Whether the last question for the mission is answered (every reply in and taken), given up on, or
        none was asked. `drain_replies` gives a question up once its timeout has passed, taking what came by
        then: zenoh may never end one (seen at start-up across two routers in namespaces), and a reply that
        comes later is not taken, so it must not keep the leader waiting for ever (seen on a loaded machine: a
        leader that never set off, every robot up, its question's one reply waiting untaken)."""
        asked = self._mission_asked
        if asked is None or all(replies is not asked for _, replies in self._pending_replies):
            return True
        return asked.complete and asked.waiting == 0

    def _query(self, selector: str) -> Replies:
        replies = get_all(self.session, selector, QUERY_TIMEOUT_S)
        self._pending_replies.append((self.monotonic() + QUERY_TIMEOUT_S, replies))
        return replies

    # ----- what comes in --------------------------------------------------------------------
    def drain(self, now: float) -> None:
        """Take the commands and the mission that came, and answer the queries waiting."""
        if not self.news.up:
            return
        self.news.up = False  # before taking: what comes meanwhile raises it again
        while self._formations is not None and (sample := self._formations.try_recv()) is not None:
            self.accept_formation(str(sample.key_expr), sample.payload.to_bytes(), now)  # its own book
        while self._missions is not None and (sample := self._missions.try_recv()) is not None:
            self.accept_mission(sample.payload.to_bytes(), now)  # not the leader's: nobody restarts its clock
        self._answer_queries()

    def drain_replies(self, now: float) -> None:
        """Take the replies that arrived, REPLIES_PER_PERIOD at most; drop the queries complete or expired."""
        if not self._pending_replies:
            return
        tick = self.monotonic()
        budget = [REPLIES_PER_PERIOD]
        self._pending_replies = [
            (deadline, replies)
            for deadline, replies in self._pending_replies
            if self._drain_replies(replies, now, budget) and tick < deadline
        ]

    def _answer_queries(self) -> None:
        own_digest = None
        while self._formation_queries is not None and (query := self._formation_queries.try_recv()) is not None:
            with query:
                asked = query.parameters.get(SYNC_DIGEST)
                if asked is not None:
                    own_digest = self.book.digest() if own_digest is None else own_digest
                    if asked == own_digest:
                        continue  # the asker holds what this robot holds: nothing to teach
                for level in range(1, len(self.book.formation.levels) + 1):
                    key = self.keys.formation(level)
                    if query.key_expr.intersects(key):
                        for message in self.book.history(level):
                            query.reply(key, encode(message))
        while self._mission_queries is not None and (query := self._mission_queries.try_recv()) is not None:
            with query:
                if self.mission_t0 is not None:
                    query.reply(self.keys.mission, encode(Mission(t0=self.mission_t0)))

    def _drain_replies(self, replies: Replies, now: float, budget: list[int]) -> bool:
        """Take the replies that have arrived, at most budget[0] (decremented); False once the
        query is complete and every reply taken."""
        complete = replies.complete  # read first: replies that land meanwhile are taken next time
        taken = replies.take(budget[0])
        budget[0] -= len(taken)
        for reply in taken:
            if reply.ok is None:
                continue
            key = str(reply.ok.key_expr)
            if key == self.keys.mission:
                self.accept_mission(reply.ok.payload.to_bytes(), now)
            else:
                self.accept_formation(key, reply.ok.payload.to_bytes(), now, self.books)
        return not complete or replies.waiting > 0

    def accept_formation(
        self, key: str, payload: bytes, now: float, books: Sequence[FormationBook] | None = None
    ) -> None:
        """Decode a formation command once and offer it to this robot's book, or to each of `books`
        (a rejection counted once, here)."""
        try:
            parsed = self.keys.parse(key)
            if parsed is None or parsed.level is None:
                raise ValueError("not a formation key of this fleet")
            message = decode(FormationMsg, payload)
            if sum(book.accept(parsed.level, message, now) for book in (books or [self.book])):
                log.info(
                    "formation level %d -> phi=%.3f alpha=%.3f beta=%.3f gamma=%.3f from %+.2f s over %.2f s",
                    parsed.level,
                    message.phi,
                    message.alpha,
                    message.beta,
                    message.gamma,
                    message.start - now,
                    message.duration,
                )
        except (WireError, CommandRejected, ValueError) as error:
            self._reject(f"formation command on {key}", error, now)

    def accept_mission(self, payload: bytes, now: float) -> None:
        try:
            mission = decode(Mission, payload)
        except WireError as error:
            self._reject("mission", error, now)
            return
        if self.mission_t0 != mission.t0:
            self.mission_t0 = mission.t0
            log.info("fleet started at %.3f", mission.t0)
