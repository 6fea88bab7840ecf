"""The leader's question for a running mission (fleet.runtime.formation_sync): answered, or given up on."""

from __future__ import annotations

from memory_bridge import VirtualClock
from memory_zenoh import MemoryZenoh

from fleet.config import parse_config
from fleet.contract.keys import Keys
from fleet.contract.wire import Mission, encode
from fleet.core.formation import Formation
from fleet.runtime.commands import FormationBook
from fleet.runtime.formation_sync import QUERY_TIMEOUT_S, FormationSync


def leader_sync(network: MemoryZenoh, clock: VirtualClock) -> FormationSync:
    config = parse_config('[fleet]\nname = "asked"\n[[levels]]\nchildren = 1\noffsets = [[0.0, 2.0]]\n')
    book = FormationBook(Formation(config.level_specs()))
    sync = FormationSync(network.session(), Keys("asked"), book, True, clock, lambda *_: None)
    sync.declare(hears=False, syncs=True)
    return sync


def test_a_reply_that_comes_after_the_question_was_given_up_does_not_hold_the_leader() -> None:
    """A question that zenoh does not end, answered after its timeout: the asker has stopped taking its
    replies by then, and the late one must not keep it waiting for ever (a leader that never set off)."""
    network, clock = MemoryZenoh(), VirtualClock(0.0)
    held: list = []  # type: ignore[type-arg]
    network.session().declare_queryable(Keys("asked").mission, held.append)  # answers late, or never
    sync = leader_sync(network, clock)
    sync.ask_mission()
    assert not sync.mission_asked, "a question open, no reply yet"
    clock.advance(QUERY_TIMEOUT_S + 0.1)
    sync.drain_replies(clock())  # past its deadline: given up on
    held[0].reply(Keys("asked").mission, encode(Mission(t0=1_700_000_000.0)))  # and then it answers
    clock.advance(QUERY_TIMEOUT_S)
    sync.drain_replies(clock())
    assert sync.mission_asked, "the question was given up on: the leader goes on without it"


def test_a_reply_in_time_is_taken_before_the_question_counts_as_answered() -> None:
    network, clock = MemoryZenoh(), VirtualClock(0.0)
    held: list = []  # type: ignore[type-arg]
    network.session().declare_queryable(Keys("asked").mission, held.append)
    sync = leader_sync(network, clock)
    sync.ask_mission()
    held[0].reply(Keys("asked").mission, encode(Mission(t0=1_700_000_000.0)))
    assert not sync.mission_asked, "a reply waits to be taken"
    sync.drain_replies(clock())
    assert sync.mission_t0 == 1_700_000_000.0
