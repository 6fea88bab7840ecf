"""Query replies are kept up to a limit and taken a budget at a time, so a flood of replies
neither grows without bound nor lands in one control period."""

from __future__ import annotations

from typing import Any, cast

from fleet.runtime.zenoh_session import Replies


def test_replies_are_bounded_and_taken_oldest_first_within_a_budget() -> None:
    replies = Replies(limit=100)
    for k in range(250):
        replies._add(cast(Any, k))  # the callback zenoh calls; a reply is opaque here
    assert replies.dropped == 150 and replies.waiting == 100
    assert cast(list[int], replies.take(32)) == list(range(32))
    assert cast(list[int], replies.take(32)) == list(range(32, 64)) and replies.waiting == 36
    assert cast(list[int], replies.take()) == list(range(64, 100)) and replies.waiting == 0
    assert replies.take(32) == []
