"""What a vectorised host's robots hear, heard once for all of them.

Each robot of a host needs the same formation commands, the same mission, the same liveliness
tokens, and the references of its ancestors, which its siblings share. With a subscriber per
robot per key, zenoh delivers every sample once per robot and the loop drains one channel per
robot per key each period; liveliness is worse: a watcher per robot runs a Python callback per
token change per robot (a thousand robots starting in hosts: a million callbacks, and sessions
dropped while the hosts starved). Here the host declares one subscriber per key and one watcher,
drains each once a period and hands each robot's link what is its own (`FleetLink.hear_*`, with
`hears` False so the link declares none of its own). The wire is unchanged: same keys, same tokens.

A host without the leader steps as soon as the reference its top robots build on arrives: that
one key comes by callback (it keeps the sample and sets the host's wake), the others on rings.
"""

from __future__ import annotations

from collections.abc import Sequence

import zenoh

from fleet.contract.keys import Keys
from fleet.contract.wire import ReferenceLike, WireError, decode_reference
from fleet.runtime.link import (
    QUERY_TIMEOUT_S,
    REFERENCE_RING,
    REPLIES_PER_PERIOD,
    SYNC_PERIOD_S,
    FleetLink,
    ReferenceInbox,
)
from fleet.runtime.liveliness import LivelinessWatcher
from fleet.runtime.pacing import Wake
from fleet.runtime.zenoh_session import Replies, get_all

Samples = zenoh.Subscriber[zenoh.handlers.Handler[zenoh.Sample]]


DECODED_KEEP = 64
"""Distinct reference payloads a host keeps decoded (a few per ancestor: a period's worth and more)."""


class ReferenceDecoder:
    """Each reference payload decoded once for all of a host's robots: the host hands the same bytes to
    every robot that builds on that ancestor, and each robot's link decodes through this (a bad payload
    is still refused by each, with the same error)."""

    def __init__(self) -> None:
        self._decoded: dict[bytes, ReferenceLike | WireError] = {}

    def __call__(self, payload: bytes) -> ReferenceLike:
        decoded = self._decoded.get(payload)
        if decoded is None:
            try:
                decoded = decode_reference(payload)
            except WireError as error:
                decoded = error
            if len(self._decoded) >= DECODED_KEEP:
                self._decoded.clear()
            self._decoded[payload] = decoded
        if isinstance(decoded, WireError):
            raise WireError(str(decoded))
        return decoded


class HostEars:
    """One subscriber per key for the `links` of one host (the first syncs for all), on `session`."""

    def __init__(
        self, session: zenoh.Session, links: Sequence[FleetLink], waker: int | None = None, wake: Wake | None = None
    ) -> None:
        self.session = session
        self.links = list(links)
        self.keys: Keys = self.links[0].keys
        self.waker = waker if wake is not None else None
        """The ancestor whose references wake the host's loop (None: the host steps on its period)."""
        self._wake = wake
        self.listeners: dict[int, list[FleetLink]] = {}
        """Per ancestor, the hosted links that hear its references (nearest first in each link)."""
        self.decoder = ReferenceDecoder()
        for link in self.links:
            link.hears = False
            link.decode_reference = self.decoder
            if not link.is_leader:
                for ancestor in link.source.ancestors:
                    self.listeners.setdefault(ancestor, []).append(link)
        self.followers = [link for link in self.links if not link.is_leader]
        self._rings: dict[int, Samples] = {}
        self._inbox: ReferenceInbox | None = None
        self._inbox_sub: zenoh.Subscriber[None] | None = None
        self._mission_query: tuple[float, Replies] | None = None
        self._next_mission_query = 0.0

    def declare(self) -> None:
        """Declare the host's subscribers and watcher: before any robot's token, so that whoever sees a
        hosted robot alive can reach what it hears."""
        s, k = self.session, self.keys
        self.liveliness = LivelinessWatcher(s, k)
        for link in self.links:
            link.liveliness = self.liveliness
        self._formation = s.declare_subscriber(k.every_formation, zenoh.handlers.FifoChannel(256))
        self._mission: Samples | None = None
        if self.followers:
            self._mission = s.declare_subscriber(k.mission, zenoh.handlers.RingChannel(4))
        robots = self.links[0].hierarchy.robots
        for ancestor in self.listeners:
            key = k.reference(robots[ancestor].label)
            if ancestor == self.waker and self._wake is not None:
                self._inbox = inbox = ReferenceInbox(ancestor, self._wake)  # arrivals not stamped
                # Called on zenoh's own thread: it only keeps the sample and wakes the loop.
                self._inbox_sub = s.declare_subscriber(key, zenoh.handlers.Callback(inbox, indirect=False))
            else:
                self._rings[ancestor] = s.declare_subscriber(key, zenoh.handlers.RingChannel(REFERENCE_RING))
        if self.followers:  # a host that comes up after the start learns it at once
            self.ask_mission(self.links[0].monotonic())

    def ask_mission(self, tick: float) -> None:
        """Ask for the fleet's start (on the links' monotonic clock `tick`), for every hosted robot that has
        not heard it, every SYNC_PERIOD_S until they all have: one query a host, not one a robot."""
        if tick < self._next_mission_query or all(link.mission_t0 is not None for link in self.followers):
            return
        self._mission_query = (tick + QUERY_TIMEOUT_S, get_all(self.session, self.keys.mission, QUERY_TIMEOUT_S))
        self._next_mission_query = tick + SYNC_PERIOD_S

    def drain(self, now: float) -> None:
        """Hand each hosted link what arrived since the last period."""
        first = self.links[0]
        if self.followers:
            tick = first.monotonic()
            self.ask_mission(tick)
            if self._mission_query is not None:
                deadline, replies = self._mission_query
                complete = replies.complete  # read first: replies that land meanwhile are taken next time
                for reply in replies.take(REPLIES_PER_PERIOD):
                    if reply.ok is not None:
                        payload = reply.ok.payload.to_bytes()
                        for link in self.followers:
                            link.hear_mission(payload, now)
                if (complete and not replies.waiting) or tick >= deadline:
                    self._mission_query = None
        while (sample := self._formation.try_recv()) is not None:  # the first link's syncs_for: every book
            first.hear_formation(str(sample.key_expr), sample.payload.to_bytes(), now)
        while self._mission is not None and (sample := self._mission.try_recv()) is not None:
            payload = sample.payload.to_bytes()
            for link in self.followers:
                link.hear_mission(payload, now)
        alive = self.liveliness.take_change()
        if alive is not None:
            for link in self.followers:
                link.hear_alive(alive)
        if self._inbox is not None and self.waker is not None:
            self._wake.clear()  # type: ignore[union-attr]  # what arrives from here on is news for the next step
            while (waiting := self._inbox.take()) is not None:
                self._hand(self.waker, waiting[0], now)
        for ancestor, ring in self._rings.items():
            while (sample := ring.try_recv()) is not None:
                self._hand(ancestor, sample.payload.to_bytes(), now)

    def _hand(self, ancestor: int, payload: bytes, now: float) -> None:
        for link in self.listeners[ancestor]:
            link.hear_reference(ancestor, payload, now)

    def close(self) -> None:
        """Undeclare the host's subscribers and watcher (the robots' tokens are their links')."""
        for subscriber in (*self._rings.values(), self._formation, self._mission):
            if subscriber is not None:
                subscriber.undeclare()
        if self._inbox_sub is not None:
            self._inbox_sub.undeclare()
        self.liveliness.undeclare()
