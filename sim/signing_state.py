"""One MAVLink 2 signing state per vehicle, shared by every connection and kept across restarts.

ArduPilot keeps a single table of the last accepted timestamp of each signed stream (link id,
system, component) for all its channels, and stores its own signing timestamp, so a signed
frame sniffed on one link is refused on any other and after a reboot. Each client's pymavlink
decoder gets the same stream table (pymavlink refuses a timestamp not newer than its stream's
and a new stream more than 60 s older than the vehicle's timestamp); this module keeps that
table and the timestamp in a small JSON file, written atomically and at most once a second.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

from fleet.contract.kept import write_whole

log = logging.getLogger("sim.signing_state")

SAVE_PERIOD_S = 1.0
"""A changed state reaches the file within this long (and on close)."""


class SigningState:
    """The vehicle's signing timestamp (10 µs units since 2015) and its streams' last timestamps."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self.timestamp = 0
        self.streams: dict[tuple[int, int, int], int] = {}
        """(link id, system, component) -> last accepted timestamp; shared by every decoder."""
        self._saved: tuple[int, dict[tuple[int, int, int], int]] = (0, {})
        self._next_save_s = 0.0
        self._load()

    def _load(self) -> None:
        if self.path is None or not self.path.is_file():
            return
        try:
            data = json.loads(self.path.read_text())
            self.timestamp = int(data["timestamp"])
            for link_id, system, component, stamp in data["streams"]:
                self.streams[(int(link_id), int(system), int(component))] = int(stamp)
        except (OSError, ValueError, KeyError, TypeError) as error:
            log.warning("%s: unreadable signing state (%s); starting from the clock", self.path, error)
            self.timestamp, self.streams = 0, {}
            return
        self._saved = (self.timestamp, dict(self.streams))
        log.info("signing state from %s: %d streams", self.path, len(self.streams))

    def newest(self) -> int:
        """The latest timestamp the vehicle has sent or accepted."""
        return max([self.timestamp, *self.streams.values()])

    def save(self, now_s: float, force: bool = False) -> None:
        """Write the state if it changed, at most once per SAVE_PERIOD_S unless `force`."""
        if self.path is None or (not force and now_s < self._next_save_s):
            return
        current = (self.timestamp, dict(self.streams))
        if current == self._saved:
            return
        self._next_save_s = now_s + SAVE_PERIOD_S
        data = {"timestamp": self.timestamp, "streams": [[*key, stamp] for key, stamp in sorted(self.streams.items())]}
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            write_whole(self.path, json.dumps(data))
        except OSError as error:
            log.warning("%s: cannot save the signing state: %s", self.path, error.strerror)
            return
        self._saved = current
