"""Recording a fleet to MCAP: one channel per key, JSON messages with the wire's fields.

`Recording` is the file; it knows nothing of zenoh, so `fleet sim` writes to it directly on its
simulated clock and `fleet record` feeds it from a live fleet. Chunks are finished every
`FLUSH_PERIOD_S`, so a recorder that is killed leaves a file readable up to its last flush.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path
from typing import Any

import zenoh
from mcap.writer import CompressionType, Writer

from fleet.config import FleetConfig
from fleet.wire import FormationMsg, Mission, Pose, Reference, Status, WireError, Message, decode
from fleet.zenoh_session import open_session

log = logging.getLogger("fleet.record")

FLUSH_PERIOD_S = 1.0

# The payload model of each key family, by the path segment after `fleet/<name>/`.
MODELS: dict[str, type[Message]] = {
    "pose": Pose,
    "reference": Reference,
    "formation": FormationMsg,
    "mission": Mission,
    "status": Status,
}


def model_for_key(key: str) -> type[Message] | None:
    parts = key.split("/")
    return MODELS.get(parts[2]) if len(parts) > 2 and parts[0] == "fleet" else None


class Recording:
    """An MCAP file being written; thread-safe, finished by `close()`."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("wb")
        self._writer = Writer(self._file, chunk_size=256 * 1024, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="hierarchical-fleet")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._lock = threading.Lock()
        self._last_flush = time.monotonic()
        self.messages = 0
        self._closed = False

    def _schema(self, model: type[Message]) -> int:
        name = model.__name__
        if name not in self._schemas:
            schema = json.dumps(model.model_json_schema()).encode()
            self._schemas[name] = self._writer.register_schema(name, "jsonschema", schema)
        return self._schemas[name]

    def _channel(self, topic: str, model: type[Message]) -> int:
        if topic not in self._channels:
            self._channels[topic] = self._writer.register_channel(topic, "json", self._schema(model))
        return self._channels[topic]

    def write(self, topic: str, message: Message, log_time_s: float, publish_time_s: float | None = None) -> None:
        data = json.dumps(message.model_dump()).encode()
        self.write_json(topic, type(message), data, log_time_s, publish_time_s)

    def write_json(
        self, topic: str, model: type[Message], data: bytes, log_time_s: float, publish_time_s: float | None = None
    ) -> None:
        with self._lock:
            if self._closed:
                return
            channel = self._channel(topic, model)
            log_ns = int(log_time_s * 1e9)
            publish_ns = log_ns if publish_time_s is None else int(publish_time_s * 1e9)
            self._writer.add_message(channel, log_time=log_ns, data=data, publish_time=publish_ns)
            self.messages += 1
            if time.monotonic() - self._last_flush >= FLUSH_PERIOD_S:
                self._writer.flush()
                self._last_flush = time.monotonic()

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._writer.finish()
            self._file.close()


def message_time(message: Message, fallback_s: float) -> float:
    """The time a message speaks of: its `t`, a command's `start`, a mission's `t0`."""
    data: dict[str, Any] = message.model_dump()
    for field in ("t", "t0"):
        if field in data:
            return float(data[field])
    return fallback_s


def record_fleet(config: FleetConfig, path: str | Path, stop: threading.Event) -> int:
    """`fleet record`: every key of the fleet into `path` until `stop`; returns messages written."""
    recording = Recording(path)
    rejected = 0

    def on_sample(sample: zenoh.Sample) -> None:
        nonlocal rejected
        key = str(sample.key_expr)
        model = model_for_key(key)
        if model is None:
            return
        try:
            message = decode(model, sample.payload.to_bytes())
        except WireError:
            rejected += 1
            return
        now = time.time()
        recording.write(key, message, log_time_s=now, publish_time_s=message_time(message, now))

    try:
        with open_session(config.zenoh) as session:
            prefix = f"fleet/{config.fleet.name}"
            session.declare_subscriber(f"{prefix}/**", on_sample)
            token = session.liveliness().declare_token(f"{prefix}/tools/record")
            log.info("recording fleet/%s/** to %s", config.fleet.name, path)
            stop.wait()
            token.undeclare()
    finally:
        recording.close()
    log.info("wrote %d messages to %s (%d payloads rejected)", recording.messages, path, rejected)
    return recording.messages
