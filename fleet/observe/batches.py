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

CACHED_SHAPES = 1024
"""The batch shapes (a process's robots of one family, in order) whose per-robot keys are kept."""


class BatchReader:
    """Opens the batches of a fleet whose processes run `groups` of robots."""

    def __init__(self, keys: Keys, groups: Sequence[Sequence[Label]]) -> None:
        self._groups = {keys.batch(group[0]): frozenset(label.key() for label in group) for group in groups if group}
        self._prefix = keys.every_batch.removesuffix("**")
        self._pose = f"{keys.prefix}/pose/"
        self._reference = f"{keys.prefix}/reference/"
        self._shapes: dict[tuple[str, str, tuple[str, ...]], Shape] = {}

    def is_batch(self, key: str) -> bool:
        return key.startswith(self._prefix)

    def open(self, key: str, payload: bytes) -> Opened:
        """The batch put on `key`, each payload under its robot's own key. WireError for a batch refused
        whole: from no process of the config's groups, or not a `Batch`."""
        group = self._groups.get(key)
        if group is None:
            raise WireError(f"{key}: no process of the config's groups puts a batch there")
        batch = decode(Batch, payload)
        poses = self._family(key, self._pose, group, batch.pose)
        references = self._family(key, self._reference, group, batch.reference)
        strangers = len(batch.pose) + len(batch.reference) - len(poses.topics) - len(references.topics)
        return Opened(poses, references, strangers)

    def _family(self, key: str, prefix: str, group: frozenset[str], entries: dict[str, bytes]) -> Family:
        """One family's entries of a batch from `key`: those of its sender's group, under their own keys."""
        labels = tuple(entries)
        shape = self._shapes.get((key, prefix, labels))
        if shape is None:
            if len(self._shapes) >= CACHED_SHAPES:  # a process whose robots change every period: start again
                self._shapes.clear()
            kept = [n for n, label in enumerate(labels) if label in group]
            shape = Shape(tuple(prefix + labels[n] for n in kept), None if len(kept) == len(labels) else kept)
            self._shapes[key, prefix, labels] = shape
        payloads = list(entries.values())
        return Family(shape.topics, payloads if shape.kept is None else [payloads[n] for n in shape.kept])


@dataclass(frozen=True, slots=True)
class Shape:
    """What a batch of given robots opens into: the per-robot keys of those of its sender's group, and
    their places among its entries (None: every one)."""

    topics: tuple[str, ...]
    kept: list[int] | None


@dataclass(frozen=True, slots=True)
class Family:
    """A batch's poses (or references): per robot of its sender's group its own key and payload. A batch of
    the same robots as one before gives the same `topics` object, so what a reader keeps by it can be too."""

    topics: tuple[str, ...]
    payloads: list[bytes]


@dataclass(frozen=True, slots=True)
class Opened:
    """A batch opened: its poses and references, and how many entries were refused (robots not of its
    sender's group)."""

    poses: Family
    references: Family
    strangers: int

    def pairs(self) -> list[tuple[str, bytes]]:
        """Every (per-robot key, payload), poses first."""
        poses, references = self.poses, self.references
        return [
            *zip(poses.topics, poses.payloads, strict=True),
            *zip(references.topics, references.payloads, strict=True),
        ]
