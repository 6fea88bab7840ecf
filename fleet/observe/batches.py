"""Watchers' batches opened: each process's `Batch` of a period into the per-robot samples it holds.

A batch names its sender by its key (`batch/<first robot>`), and may carry only the robots of that
sender's group, as `fleet launch` groups them (`host_groups`: one robot an agent, or a host's
robots). An entry for any other robot is refused and counted, as the router's access rules would
refuse its put on that robot's own key: a compromised process cannot speak for robots it does not
run through a watcher either. A process grouped otherwise than the config says (`fleet host
--robots` by hand) has its batch refused whole; watch such a fleet with the per-robot keys.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from fleet.contract.keys import Keys
from fleet.contract.wire import Batch, WireError, decode
from fleet.core.hierarchy import Label


class BatchReader:
    """Opens the batches of a fleet whose processes run `groups` of robots."""

    def __init__(self, keys: Keys, groups: Sequence[Sequence[Label]]) -> None:
        self._groups = {keys.batch(group[0]): frozenset(label.key() for label in group) for group in groups if group}
        self._prefix = keys.every_batch.removesuffix("**")
        self._pose = f"{keys.prefix}/pose/"
        self._reference = f"{keys.prefix}/reference/"

    def is_batch(self, key: str) -> bool:
        return key.startswith(self._prefix)

    def open(self, key: str, payload: bytes) -> Opened:
        """The batch put on `key`, each payload under its robot's own key. WireError for a batch refused
        whole: from no process of the config's groups, or not a `Batch`."""
        group = self._groups.get(key)
        if group is None:
            raise WireError(f"{key}: no process of the config's groups puts a batch there")
        batch = decode(Batch, payload)
        poses = [(self._pose + label, data) for label, data in batch.pose.items() if label in group]
        references = [(self._reference + label, data) for label, data in batch.reference.items() if label in group]
        return Opened(poses, references, len(batch.pose) + len(batch.reference) - len(poses) - len(references))


@dataclass(frozen=True, slots=True)
class Opened:
    """A batch opened: its poses and references as (per-robot key, payload), and how many entries were
    refused (robots not of its sender's group)."""

    poses: list[tuple[str, bytes]]
    references: list[tuple[str, bytes]]
    strangers: int

    def pairs(self) -> list[tuple[str, bytes]]:
        """Every (per-robot key, payload), poses first."""
        return self.poses + self.references
