"""Formation commands between the wire and the core: validation, and the book an agent keeps.

A command is checked twice before use: the wire model bounds every field, then the target must
be a pseudo-rigid transform (α > 0, β > 0, αβ > γ²) of an existing level. A rejected command is
reported with its reason and never applied. Every agent keeps the commands it accepted and
answers queries for them, so a robot that joins late or restarts learns each level's current
command from whoever is alive, not from luck.
"""

from __future__ import annotations

from dataclasses import dataclass

from fleet.contract.wire import FormationMsg
from fleet.core.formation import Formation
from fleet.core.timeline import FormationCommand
from fleet.core.transform import TransformParams, validation_error

# Commands kept per level for late joiners; older ones no longer shape the transform once a
# later command has finished its transition, but the latest few are enough to rebuild it.
HISTORY_PER_LEVEL = 32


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
    """The formation commands one process has accepted, applied to its formation's timelines."""

    formation: Formation

    def accept(self, level: int, message: FormationMsg) -> bool:
        """Apply a command; True if it was new. Raises CommandRejected with the reason."""
        if not 1 <= level <= len(self.formation.levels):
            raise CommandRejected(f"level {level} does not exist (levels 1..{len(self.formation.levels)})")
        return self.formation.timeline(level).add(to_command(message))

    def history(self, level: int) -> list[FormationMsg]:
        commands = self.formation.timeline(level).commands[-HISTORY_PER_LEVEL:]
        return [to_message(c) for c in commands]
