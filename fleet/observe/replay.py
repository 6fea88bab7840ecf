"""`fleet replay`: a recording's raw channels back onto zenoh, on the recording's own keys.

Messages go out at the pace they were logged (divided by `speed`), msgpack-encoded as the
agents send them (poses and references also in their processes' batches, `watch_batch.py`), so
`fleet view`, `fleet status` and `fleet record` see the past as they see the present. Recorded
liveliness changes become liveliness tokens held by the replay.
A replay refuses to start while any robot of the recorded fleet is alive on the router: old
poses and references must never reach live robots. Under `[security]` the router's access
rules refuse a tool's puts anyway.
With `retime`, every time a message speaks of (`t`, a mission's `t0`, a command's `start`) is
moved so that the recording's first instant is the replay's start: staleness checks then pass.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import zenoh
from pydantic import ValidationError

from fleet.config import FleetConfig
from fleet.contract.keys import BATCHED_KINDS, Keys, ParsedKey, fleet_of, parse_key
from fleet.contract.wire import encode, encode_batch, model_for_key
from fleet.core.hierarchy import Label
from fleet.observe.recording_reader import RecordedMessage, read_recording
from fleet.runtime.zenoh_session import host_groups, open_session

log = logging.getLogger("fleet.observe.replay")

TIME_FIELDS = ("t", "t0", "start")


@dataclass(frozen=True)
class Retime:
    """Maps a recorded instant to the replay's clock: new = start_s + (old − first_s) / speed."""

    first_s: float
    start_s: float
    speed: float

    def __call__(self, t_s: float) -> float:
        return self.start_s + (t_s - self.first_s) / self.speed


def retimed(data: dict[str, Any], retime: Retime | None) -> dict[str, Any]:
    if retime is None:
        return data
    return {k: retime(v) if k in TIME_FIELDS and isinstance(v, (int, float)) else v for k, v in data.items()}


def raw_messages(messages: list[RecordedMessage]) -> list[RecordedMessage]:
    """The recording's wire channels (JSON on `fleet/...` topics), not the Foxglove ones."""
    return [m for m in messages if m.topic.startswith("fleet/") and m.message_encoding == "json"]


def replay(
    config: FleetConfig,
    path: str | Path,
    stop: threading.Event,
    speed: float = 1.0,
    retime: bool = False,
    clock: Any = time.time,
) -> int:
    """Publish the recording until it ends or `stop`; returns the messages published."""
    if not speed > 0.0:
        raise ValueError(f"speed must be > 0 (got {speed:g})")
    messages = raw_messages(read_recording(path).messages)
    if not messages:
        log.warning("%s holds no fleet channels", path)
        return 0
    names = {name for m in messages if (name := fleet_of(m.topic)) is not None}
    if config.fleet.name not in names:
        log.warning(
            "the recording is of fleet %s, the config names %s: replaying on the recording's keys",
            ", ".join(sorted(names)),
            config.fleet.name,
        )
    first_s = messages[0].log_time_ns * 1e-9
    first_of = {label: group[0] for group in host_groups(config) for label in group}
    published = 0
    with open_session(config.zenoh) as session:
        _refuse_live_fleets(session, names)
        publishers: dict[str, zenoh.Publisher] = {}
        tokens: dict[str, zenoh.LivelinessToken] = {}
        started_wall = clock()
        started = time.monotonic()
        mapping = Retime(first_s, started_wall, speed) if retime else None
        log.info(
            "replaying %d messages (%.1f s recorded) at %gx%s",
            len(messages),
            messages[-1].log_time_ns * 1e-9 - first_s,
            speed,
            ", retimed" if retime else "",
        )
        try:
            for message in messages:
                due = started + (message.log_time_ns * 1e-9 - first_s) / speed
                if stop.wait(max(0.0, due - time.monotonic())):
                    break
                data = json.loads(message.data)
                parsed = parse_key(message.topic)
                if parsed is not None and parsed.kind == "alive":
                    _liveliness(session, tokens, message.topic, bool(data.get("alive")))
                    published += 1
                    continue
                model = model_for_key(message.topic)
                if model is None:  # recorded schemaless: sent back as the map it was
                    payload = msgpack.packb(retimed(data, mapping), use_bin_type=True)
                else:
                    try:
                        payload = encode(model.model_validate(retimed(data, mapping)))
                    except ValidationError as error:
                        log.debug("skipping %s: %s", message.topic, error)
                        continue
                publisher = publishers.get(message.topic)
                if publisher is None:
                    publisher = publishers[message.topic] = session.declare_publisher(message.topic)
                publisher.put(payload)
                published += 1
                if parsed is not None and parsed.kind in BATCHED_KINDS and parsed.label in first_of:
                    _put_batched(session, publishers, parsed, first_of[parsed.label], payload)
        finally:
            for token in tokens.values():
                token.undeclare()
            for publisher in publishers.values():
                publisher.undeclare()
    log.info("replayed %d messages in %.1f s", published, time.monotonic() - started)
    return published


def _put_batched(
    session: zenoh.Session, publishers: dict[str, zenoh.Publisher], parsed: ParsedKey, first: Label, payload: bytes
) -> None:
    """A pose or reference again in its process's batch, as the process put it for watchers (`watch_batch.py`):
    a recorder or a viewer takes them from there."""
    key = Keys(parsed.fleet).batch(first)
    publisher = publishers.get(key)
    if publisher is None:
        publisher = publishers[key] = session.declare_publisher(key)
    entry = {parsed.label.key(): payload}  # type: ignore[union-attr]
    pose = parsed.kind == "pose"
    publisher.put(encode_batch(time.time(), entry if pose else {}, {} if pose else entry))


class LiveFleet(RuntimeError):
    """The recording's fleet is running: replaying its keys would feed old poses to live robots."""


def _refuse_live_fleets(session: zenoh.Session, names: set[str], timeout_s: float = 1.0) -> None:
    for name in sorted(names):
        alive = [
            str(r.ok.key_expr)
            for r in session.liveliness().get(Keys(name).every("alive"), timeout=timeout_s)
            if r.ok is not None
        ]
        if alive:
            raise LiveFleet(
                f"fleet {name} is running ({len(alive)} robots alive): replay it on a router of its own, "
                "e.g. a copy of the config with another [zenoh] router"
            )


def _liveliness(session: zenoh.Session, tokens: dict[str, zenoh.LivelinessToken], key: str, alive: bool) -> None:
    if alive and key not in tokens:
        tokens[key] = session.liveliness().declare_token(key)
    elif not alive and key in tokens:
        tokens.pop(key).undeclare()
