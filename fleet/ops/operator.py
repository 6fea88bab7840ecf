"""What an operator does to a running fleet: read each level's formation, change one.

`fleet formation set` validates the command before anything is sent (the merged target must be
a pseudo-rigid transform), publishes it reliably on `formation/<level>`, and then asks the
agents which commands they hold, so the operator sees how many robots took it.
"""

from __future__ import annotations

import time
from collections import defaultdict
from dataclasses import dataclass

import numpy as np
import zenoh

from fleet.config import FleetConfig
from fleet.contract.keys import Keys
from fleet.contract.wire import FormationMsg, WireError, decode, encode
from fleet.core.formation import Formation
from fleet.core.timeline import FormationCommand
from fleet.core.transform import TransformParams, derivatives, validation_error
from fleet.ops.separation import new_conflict
from fleet.runtime.authority import authority_for, commander_for
from fleet.runtime.commands import CommandRejected, FormationBook, to_command, to_message
from fleet.runtime.zenoh_session import OPERATOR, get_all

QUERY_TIMEOUT_S = 2.0


@dataclass(frozen=True)
class LevelReport:
    level: int
    value: TransformParams
    target: TransformParams
    transitioning: bool
    commands: int

    def as_dict(self) -> dict[str, object]:
        f = derivatives(self.value, TransformParams(0, 0, 0, 0), TransformParams(0, 0, 0, 0))[0]
        return {
            "level": self.level,
            "phi": self.value.phi,
            "alpha": self.value.alpha,
            "beta": self.value.beta,
            "gamma": self.value.gamma,
            "F": np.round(f, 6).tolist(),
            "target": {
                "phi": self.target.phi,
                "alpha": self.target.alpha,
                "beta": self.target.beta,
                "gamma": self.target.gamma,
            },
            "transitioning": self.transitioning,
            "commands": self.commands,
        }


def held_commands(
    session: zenoh.Session, keys: Keys, timeout_s: float = QUERY_TIMEOUT_S
) -> dict[int, dict[FormationMsg, int]]:
    """Every formation command the living agents hold, per level, with how many hold it."""
    held: dict[int, dict[FormationMsg, int]] = defaultdict(lambda: defaultdict(int))
    for reply in get_all(session, keys.every_formation, timeout_s).wait(timeout_s + 1.0):
        if reply.ok is None:
            continue
        parsed = keys.parse(str(reply.ok.key_expr))
        if parsed is None or parsed.level is None:
            continue
        try:
            message = decode(FormationMsg, reply.ok.payload.to_bytes())
        except WireError:
            continue
        held[parsed.level][message] += 1
    return held


def book_from(config: FleetConfig, held: dict[int, dict[FormationMsg, int]]) -> FormationBook:
    """The fleet's formation as the agents hold it; with `[security]` on, only commands the
    commander key signed count (whoever relayed them)."""
    book = FormationBook(config.formation(), authority_for(config))
    for level, messages in held.items():
        for message in messages:
            try:
                book.accept(level, message)
            except CommandRejected:
                pass  # an agent should never hold one, but the operator's view must not break
    return book


def report(formation: Formation, now_s: float) -> list[LevelReport]:
    reports = []
    for level in range(1, len(formation.levels) + 1):
        timeline = formation.timeline(level)
        state = timeline.at(now_s)
        moving = bool(np.any(state.rate.as_array() != 0.0))
        reports.append(LevelReport(level, state.value, timeline.target_at(now_s), moving, len(timeline.commands)))
    return reports


def merged_target(base: TransformParams, changes: dict[str, float | None]) -> TransformParams:
    target = base.with_changes(**changes)
    error = validation_error(target)
    if error is not None:
        raise CommandRejected(f"the resulting transform is invalid: {error}")
    return target


def set_formation(
    config: FleetConfig,
    session: zenoh.Session,
    level: int,
    changes: dict[str, float | None],
    in_s: float,
    duration_s: float,
    now_s: float | None = None,
    force: bool = False,
) -> tuple[FormationCommand, TransformParams, int]:
    """Publish one command starting `in_s` after `now_s` (fleet time; this host's clock if None);
    returns it, the target it replaced and how many agents now hold it. A command that brings two
    slots closer than `[robot] min_separation_m` along its transition or at its target is refused
    (CommandRejected naming the robots and the distance) unless `force`."""
    keys = Keys(config.fleet.name)
    if not 1 <= level <= len(config.levels):
        raise CommandRejected(f"--level: the fleet has levels 1..{len(config.levels)}, got {level}")
    book = book_from(config, held_commands(session, keys))
    start = (time.time() if now_s is None else now_s) + in_s
    previous = book.formation.timeline(level).target_at(start)
    target = merged_target(previous, changes)
    command = to_command(
        FormationMsg(
            phi=target.phi, alpha=target.alpha, beta=target.beta, gamma=target.gamma, start=start, duration=duration_s
        )
    )
    if not force and config.robot.min_separation_m > 0.0:
        refusal = separation_refusal(config, book.formation, level, command, start - in_s)
        if refusal is not None:
            raise CommandRejected(refusal)
    message = to_message(command)
    commander = commander_for(config, OPERATOR)  # with [security] on, the agents take signed commands only
    if commander is not None:
        message = commander.sign(level, message)
    session.put(keys.formation(level), encode(message), congestion_control=zenoh.CongestionControl.BLOCK)
    alive = sum(1 for reply in session.liveliness().get(keys.every("alive"), timeout=1.0) if reply.ok is not None)
    holders = 0
    deadline = time.monotonic() + QUERY_TIMEOUT_S + 3.0
    while time.monotonic() < deadline:
        holders = held_commands(session, keys, timeout_s=1.0).get(level, {}).get(message, 0)
        if holders >= alive:
            break
        time.sleep(0.2)
    return command, previous, holders


def separation_refusal(
    config: FleetConfig, formation: Formation, level: int, command: FormationCommand, now_s: float
) -> str | None:
    """Why `command` on `level` must not be sent (it brings two slots closer than min_separation_m, and
    closer than they would come without it, from now to its target), or None. `formation` is a scratch
    copy holding the fleet's commands; the command is added to it."""
    approach = new_conflict(formation, level, command, now_s, config.robot.min_separation_m)
    if approach is None:
        return None
    return (
        f"{approach.describe()} {approach.at_s - now_s:.1f} s from now, under [robot] min_separation_m = "
        f"{config.robot.min_separation_m:g} m (--force sends it anyway: the robots' safety layers keep them apart "
        "and the formation is not reached)"
    )
