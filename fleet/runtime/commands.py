"""Formation commands between the wire and the core: validation, and the book an agent keeps.

A command is checked twice before use: the wire model bounds every field, then the target must
be a pseudo-rigid transform (α > 0, β > 0, αβ > γ²) of an existing level. A rejected command is
reported with its reason and never applied. Every agent keeps the commands it accepted and
answers queries for them, so a robot that joins late or restarts learns each level's current
command from whoever is alive, not from luck.
"""

from __future__ import annotations

import hashlib
import struct
from dataclasses import dataclass, field

from fleet.contract.wire import FormationMsg
from fleet.core.formation import Formation
from fleet.core.timeline import MAX_COMMANDS, FormationCommand
from fleet.core.transform import TransformParams, validation_error
from fleet.runtime.authority import Authority

# Commands a level answers queries with: all it holds (its compacted timeline keeps at most
# MAX_COMMANDS), so that whoever asks rebuilds the same transform from the same anchor.
HISTORY_PER_LEVEL = MAX_COMMANDS


class CommandRejected(ValueError):
    """A formation command that must not be applied; the message is the reason."""


def to_command(message: FormationMsg) -> FormationCommand:
    target = TransformParams(message.phi, message.alpha, message.beta, message.gamma)
    error = validation_error(target)
    if error is not None:
        raise CommandRejected(error)
    return FormationCommand(message.start, target, message.duration)


def to_message(command: FormationCommand) -> FormationMsg:
    t = command.target
    return FormationMsg(
        phi=t.phi, alpha=t.alpha, beta=t.beta, gamma=t.gamma, start=command.start_s, duration=command.duration_s
    )


@dataclass
class FormationBook:
    """The formation commands one process has accepted, applied to its formation's timelines.

    With an `authority` (`[security]` on), a command counts only if the commander key signed it,
    however it arrived; the book keeps each command's signed message, so that the history it
    relays verifies everywhere. Each level holds a bounded, compacted list (`Timeline`): a command
    already held or too old to matter is dropped before its signature is checked.
    """

    formation: Formation
    authority: Authority | None = None
    _messages: dict[tuple[int, FormationCommand], FormationMsg] = field(default_factory=dict)
    _digest: tuple[tuple[tuple[FormationCommand, ...], ...], str] | None = None

    def accept(self, level: int, message: FormationMsg, now_s: float | None = None) -> bool:
        """Apply a command (compacting at `now_s`); True if it was new. Raises CommandRejected with
        the reason, including an unsigned or forged command when the book has an authority."""
        if not 1 <= level <= len(self.formation.levels):
            raise CommandRejected(f"level {level} does not exist (levels 1..{len(self.formation.levels)})")
        command = to_command(message)
        timeline = self.formation.timeline(level)
        if now_s is not None:
            timeline.compact(now_s)  # what ended since the last command also makes older ones obsolete
        if timeline.holds(command) or timeline.obsolete(command):
            return False
        if self.authority is not None:
            refusal = self.authority.refusal(level, message)
            if refusal is not None:
                raise CommandRejected(refusal)
        if not timeline.add(command, now_s):
            return False
        self._messages[(level, command)] = message
        if len(self._messages) > len(self.formation.levels) * MAX_COMMANDS:
            self._forget_dropped()
        return True

    def _forget_dropped(self) -> None:
        held = {
            (level, c)
            for level in range(1, len(self.formation.levels) + 1)
            for c in self.formation.timeline(level).commands
        }
        self._messages = {key: m for key, m in self._messages.items() if key in held}

    def digest(self) -> str:
        """A short hex digest of every command held, level by level: two books with the same digest
        answer a query with the same history, so a robot need not teach one that holds its own.
        Recomputed only when a timeline's commands change."""
        held = tuple(self.formation.timeline(level).commands for level in range(1, len(self.formation.levels) + 1))
        if self._digest is not None and self._digest[0] == held:
            return self._digest[1]
        hasher = hashlib.blake2b(digest_size=8)
        for level, commands in enumerate(held, start=1):
            hasher.update(struct.pack("<II", level, len(commands)))
            for c in commands:
                t = c.target
                hasher.update(struct.pack("<6d", c.start_s, c.duration_s, t.phi, t.alpha, t.beta, t.gamma))
        self._digest = (held, hasher.hexdigest())
        return self._digest[1]

    def history(self, level: int) -> list[FormationMsg]:
        commands = self.formation.timeline(level).commands[-HISTORY_PER_LEVEL:]
        return [self._messages.get((level, c)) or to_message(c) for c in commands]
