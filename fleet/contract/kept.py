"""A few numbers a process keeps on disk for the one that replaces it after a restart.

A restarted robot process should carry on from where its predecessor stopped (its vehicle's pose, the
leader's place on its path), as a real robot's state outlives its software. The numbers are written
whole and renamed, so a reader never sees half a file; a missing, broken or non-finite file reads as
nothing kept.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

KEPT_DIR = Path("out")
"""Where `fleet launch`'s robots keep their state (relative to its working directory, beside the logs)."""


class Kept:
    """`count` finite numbers at `path`: `save` at most every `period_s` of the caller's clock, `load`."""

    def __init__(self, path: Path, count: int, period_s: float) -> None:
        self.path = path
        self.count = count
        self.period_s = period_s
        self.due_s = -math.inf
        """When the next `save` writes (a caller with much to gather may ask first)."""
        path.parent.mkdir(parents=True, exist_ok=True)

    def load(self) -> tuple[float, ...] | None:
        """The numbers last saved, or None (no file, or not `count` finite numbers)."""
        try:
            values = tuple(float(v) for v in json.loads(self.path.read_text()))
        except (OSError, ValueError, TypeError):
            return None
        if len(values) != self.count or not all(math.isfinite(v) for v in values):
            return None
        return values

    def save(self, now_s: float, *values: float, force: bool = False) -> None:
        if now_s < self.due_s and not force:
            return
        self.due_s = now_s + self.period_s
        try:
            write_whole(self.path, json.dumps(list(values)))
        except OSError:
            pass  # a full or read-only disk: the robot goes on; a restart starts as from its config


def write_whole(path: Path, text: str) -> None:
    """Write `text` beside `path` and rename it there: a reader sees the old file or the new, never half."""
    temporary = path.with_suffix(".tmp")
    temporary.write_text(text)
    os.replace(temporary, path)
