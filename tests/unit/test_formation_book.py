"""The bounded formation book: compaction keeps F(t), floods of old commands are refused cheaply,
and with a commander key only signed commands count, however they arrive."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest

from fleet.config import parse_config
from fleet.contract.wire import FormationMsg
from fleet.core.timeline import MAX_COMMANDS, FormationCommand, Timeline
from fleet.core.transform import TransformParams
from fleet.ops.credentials import generate
from fleet.runtime.authority import authority_for, commander_for
from fleet.runtime.commands import CommandRejected, FormationBook, to_message

BASE = (Path(__file__).resolve().parents[2] / "configs" / "example1.toml").read_text()
INITIAL = TransformParams(0.0, 1.0, 1.0, 0.0)
T0 = 1.8e9  # a fleet time: UNIX seconds


def commands(seed: int, count: int) -> list[FormationCommand]:
    """Commands with transitions that overlap, interrupt each other and leave gaps."""
    rng = random.Random(seed)
    out, start = [], 0.0
    for _ in range(count):
        start += rng.choice([0.3, 1.0, 2.5, 4.0])
        target = TransformParams(rng.uniform(-1, 1), rng.uniform(0.5, 2), rng.uniform(0.5, 2), rng.uniform(-0.2, 0.2))
        out.append(FormationCommand(start, target, rng.choice([0.0, 0.5, 2.0, 3.0])))
    return out


def values(timeline: Timeline, times: np.ndarray) -> np.ndarray:
    return np.array([timeline.at(float(t)).value.as_array() for t in times])


@pytest.mark.parametrize("seed", range(5))
def test_books_fed_in_different_orders_and_compacted_agree_after_the_compaction(seed: int) -> None:
    held = commands(seed, 40)
    full = Timeline(INITIAL)
    for command in held:
        full.add(command)
    now = held[25].start_s + 0.1
    shuffled = held[:]
    random.Random(seed + 100).shuffle(shuffled)
    first, second = Timeline(INITIAL), Timeline(INITIAL)
    for k, command in enumerate(shuffled):
        first.add(command, now_s=now)  # compacts as it goes, at the same instant
        second.add(command, now_s=now if k % 3 == 0 else None)
    second.compact(now)
    later = np.linspace(now, held[-1].start_s + 5.0, 400)
    np.testing.assert_allclose(values(first, later), values(full, later), atol=1e-12)
    np.testing.assert_allclose(values(second, later), values(full, later), atol=1e-12)
    assert len(first.commands) < len(full.commands)  # something was dropped
    assert first.commands == second.commands


def test_an_anchor_keeps_its_transition_and_older_commands_are_refused() -> None:
    timeline = Timeline(INITIAL)
    a = FormationCommand(0.0, TransformParams(0.0, 2.0, 1.0, 0.0), 2.0)
    b = FormationCommand(1.0, TransformParams(0.0, 3.0, 1.0, 0.0), 2.0)  # interrupts a
    c = FormationCommand(10.0, TransformParams(0.0, 1.5, 1.0, 0.0), 4.0)  # b has ended before c
    for command in (a, b, c):
        timeline.add(command)
    during_c = values(timeline, np.array([11.0, 12.5]))
    assert timeline.compact(now_s=20.0) == 2 and timeline.commands == (c,)
    np.testing.assert_allclose(values(timeline, np.array([11.0, 12.5])), during_c)
    assert timeline.obsolete(a) and not timeline.add(FormationCommand(5.0, INITIAL, 0.0))
    assert timeline.add(FormationCommand(12.0, INITIAL, 1.0))  # interrupts c: it still counts


def test_a_flood_of_commands_is_bounded() -> None:
    timeline = Timeline(INITIAL)
    future = [FormationCommand(1000.0 + k, INITIAL, 0.0) for k in range(3 * MAX_COMMANDS)]
    accepted = sum(timeline.add(command, now_s=0.0) for command in reversed(future))
    assert len(timeline.commands) == MAX_COMMANDS and accepted == 3 * MAX_COMMANDS  # each evicted a later one
    assert timeline.commands == tuple(future[:MAX_COMMANDS])  # the earliest, whatever the order of arrival
    assert not timeline.add(FormationCommand(5000.0, INITIAL, 0.0), now_s=0.0)
    old = [FormationCommand(float(k), INITIAL, 0.0) for k in range(500)]
    for command in old:
        timeline.add(command, now_s=600.0)
    assert len(timeline.commands) <= MAX_COMMANDS and timeline.commands[0] == old[-1]
    assert sum(timeline.add(command, now_s=600.0) for command in old) == 0  # all obsolete now


def test_a_signed_book_takes_only_the_commander_s_commands(tmp_path: Path) -> None:
    secured = BASE + '\n[security]\ndir = "keys"\nusrpwd = true\nacl = true\n'
    config = parse_config(secured, base_dir=tmp_path)
    generate(config, tmp_path / "keys")
    commander = commander_for(config, "operator")
    assert commander is not None
    book = FormationBook(config.formation(), authority_for(config))
    message = to_message(FormationCommand(T0 + 100.0, TransformParams(0.0, 1.0, 4.0, 0.0), 1.0))
    with pytest.raises(CommandRejected, match="unsigned"):
        book.accept(1, message, now_s=T0)
    with pytest.raises(CommandRejected, match="bad commander signature"):
        book.accept(1, message.model_copy(update={"by": "robot-1-0-1", "sig": "ab" * 64}), now_s=T0)
    signed = commander.sign(1, message)
    assert book.accept(1, signed, now_s=T0) and not book.accept(1, signed, now_s=T0)
    assert book.history(1) == [signed]  # relayed as signed: it verifies wherever it goes
    assert FormationBook(config.formation()).accept(1, message)  # without [security]: as before
    assert isinstance(signed, FormationMsg) and book.formation.timeline(1).target_at(T0 + 200.0).beta == 4.0
