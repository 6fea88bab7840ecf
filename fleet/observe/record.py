"""Recording a fleet to MCAP: one channel per key, JSON messages with the wire's fields.

`Recording` is the file; it knows nothing of zenoh, so `fleet sim` writes to it directly on its
simulated clock and `fleet record` feeds it from a live fleet. Chunks are finished every
`FLUSH_PERIOD_S`, so a recorder that is killed leaves a file readable up to its last flush.

A key this module has no model for (a newer sender's) is still recorded: its msgpack map as
JSON on a channel whose schema, `{}`, holds of any JSON. A live recording (`record_fleet`) takes
what arrives through `fleet.observe.record_intake` (queued on arrival, written in batches), may
keep only some robots or some families at a lower rate (`fleet.observe.record_options`), and says
in its metadata `fleet-recording` what it received, wrote and knows it missed
(`fleet.observe.record_ledger`).

Given the fleet's config, a recording also holds what Foxglove shows with no set-up: the scene
of `fleet.observe.scene_foxglove` (`/scene`, `/tf`, `/formation_error`) every `SCENE_PERIOD_S` of log
time, and the config's TOML text as metadata `fleet-config` (key `toml`; secrets blanked, named in
key `redacted`). Liveliness changes go
on the `alive/<level>/<i>/<j>` topics as JSON `Liveliness`.
"""

from __future__ import annotations

import json
import logging
import re
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import foxglove
import numpy as np
import zenoh
from foxglove.mcap import MCAPWriteOptions

from fleet.config import FleetConfig
from fleet.contract.keys import Keys
from fleet.contract.wire import Message
from fleet.core.arrays import Array
from fleet.observe.record_intake import DRAIN_PERIOD_S, FINAL_DRAIN_S, Intake
from fleet.observe.record_ledger import METADATA_NAME, Ledger
from fleet.observe.record_options import RecordOptions
from fleet.observe.scene import SafetySummary, SceneState, formation_error, safety_summary
from fleet.observe.scene_foxglove import (
    ERROR_TOPIC,
    SCENE_TOPIC,
    TF_TOPIC,
    encode_error,
    error_json_schema,
    frame_transforms,
    scene_update,
    schema_record,
)
from fleet.runtime.liveliness import LivelinessWatcher
from fleet.runtime.zenoh_session import Replies, get_all, host_groups, open_session

log = logging.getLogger("fleet.observe.record")

FLUSH_PERIOD_S = 1.0
SCENE_PERIOD_S = 0.1
SCENE_SHARE = 0.05
"""A live recorder draws its scene in at most this share of a core, unless `--rate-hz scene=` is given:
the scene is the robots' poses and slots drawn again (`fleet plot` draws it from them), and a big fleet's
costs more than recording them (docs/benchmarks.md, "Watching"). A scene's cost is the CPU its thread spent
on it: measured on the wall clock, the time a recorder below the robots waited for them counted too, and on
a loaded machine 9 robots' recording had 2 scenes in 9 s."""
CONFIG_METADATA = "fleet-config"


_SIGNING_KEY = re.compile(r'(signing_key\s*=\s*["\'])([0-9a-fA-F]{64})(["\'])')


def redacted_config(text: str) -> tuple[str, list[str]]:
    """The config's text with its secrets blanked (the MAVLink signing key becomes 64 zeros, so
    the text still parses), and the names of what was blanked."""
    blanked, count = _SIGNING_KEY.subn(lambda m: m.group(1) + "0" * 64 + m.group(3), text)
    return blanked, (["bridge.signing_key"] if count else [])


SAFETY_TOPIC = "/safety"
"""The closest pair of robots and the closest approach to an obstacle, with every scene (`SafetySummary`)."""


class Recording:
    """An MCAP file being written; thread-safe, finished by `close()`."""

    def __init__(
        self,
        path: str | Path,
        config: FleetConfig | None = None,
        config_text: str | None = None,
        scene_period_s: float = SCENE_PERIOD_S,
        scene_share: float | None = None,
    ) -> None:
        """`scene_share` (a live recorder): the scene is drawn less often than every `scene_period_s` when
        drawing it would take more than this share of a core (a scene of 1000 robots takes
        tens of milliseconds: at 10 Hz, more than all their poses and references)."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # foxglove-sdk's writer (Rust): a message costs a call, its framing, chunking and zstd are not Python's,
        # a third of the Python `mcap` writer's cost a message (docs/benchmarks.md, "Watching"). Its own
        # context, so nothing else of the process (a live view) sees these channels. No message indexes
        # (optional in MCAP; readers seek by chunk): a writer holds every chunk's index until the summary, and
        # with one per channel they grew 10-16 MB an hour at a flush a second. One thread: the recorder's.
        # Without seeking, a chunk is written whole once finished, never its header first and its lengths
        # after: a recorder killed mid-chunk leaves a file whose last record ends where the file does. zstd at
        # level 1: a fifth less of a message's cost than the default (3), the file no larger (a fleet's JSON).
        self._context = foxglove.Context()
        options = MCAPWriteOptions(
            chunk_size=256 * 1024,
            emit_message_indexes=False,
            compression_threads=0,
            compression_level=1,
            disable_seeking=True,
        )
        self._writer = foxglove.open_mcap(
            str(self.path), allow_overwrite=True, context=self._context, writer_options=options
        )
        self._schemas: dict[str, foxglove.Schema] = {}
        self._channels: dict[str, foxglove.Channel] = {}
        self._lock = threading.Lock()
        self._last_flush = time.monotonic()
        self.messages = 0
        self.written: Counter[str] = Counter()
        """Messages written per topic, the scene's included: what the file's statistics will count."""
        self._pending: dict[tuple[type[Message], str], tuple[int, Sequence[str], Array]] = {}
        """The poses and references written by value since the last scene, as written: per (model, first topic) of
        a `write_rows` (a process's batch; one topic of `write_values`) the newest one's sequence number, topics and
        values. Only a scene reads them, ten times a second at most, so nothing is taken apart before."""
        self._pending_seq = 0
        self._loggers: dict[str, Callable[[bytes, int], None]] = {}
        """Per topic of `write_rows`, its channel's log."""
        self._closed = False
        self._scene = None
        if config is not None:
            separation_m = config.robot.min_separation_m if config.safety.on(config.robot) else 0.0
            self._scene = SceneState(config.hierarchy, separation_m=separation_m, world=config.world_map)
        self.scene_period_s = scene_period_s
        self.scene_share = scene_share
        self._next_scene_s = float("-inf")
        self._last_log_s: float | None = None
        if config_text is not None:
            name = config.fleet.name if config is not None else ""
            text, redacted = redacted_config(config_text)
            self._writer.write_metadata(CONFIG_METADATA, {"toml": text, "fleet": name, "redacted": ",".join(redacted)})

    def _schema(self, name: str, encoding: str, data: Callable[[], bytes]) -> foxglove.Schema:
        if name not in self._schemas:
            self._schemas[name] = foxglove.Schema(name=name, encoding=encoding, data=data())
        return self._schemas[name]

    def _new_channel(self, topic: str, encoding: str, schema: foxglove.Schema | None) -> foxglove.Channel:
        channel = self._channels[topic] = foxglove.Channel(
            topic, message_encoding=encoding, schema=schema, context=self._context
        )
        return channel

    def _channel(self, topic: str, model: type[Message]) -> foxglove.Channel:
        channel = self._channels.get(topic)
        if channel is None:
            schema = self._schema(model.__name__, "jsonschema", lambda: json.dumps(model.model_json_schema()).encode())
            channel = self._new_channel(topic, "json", schema)
        return channel

    def _logger(self, topic: str, model: type[Message]) -> Callable[[bytes, int], None]:
        """The log of `topic`'s channel, as `write_rows` calls it (bytes, log time in ns): the SDK's native
        channel's own, past the Python wrapper's checks of the message's type (a sixth of a pose's cost)."""
        channel = self._channel(topic, model)
        base = getattr(channel, "base", None)  # foxglove-sdk's BaseChannel (Rust), 0.30
        log = self._loggers[topic] = base.log if base is not None else lambda data, ns: channel.log(data, log_time=ns)
        return log

    def _foxglove_channel(self, topic: str, message_type: Any) -> foxglove.Channel:
        channel = self._channels.get(topic)
        if channel is None:
            record = schema_record(message_type)
            schema = self._schema(record.name, record.encoding, lambda: record.data)
            channel = self._new_channel(topic, record.message_encoding, schema)
        return channel

    def _json_channel(self, topic: str, name: str, schema: dict[str, Any]) -> foxglove.Channel:
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._new_channel(
                topic, "json", self._schema(name, "jsonschema", lambda: json.dumps(schema).encode())
            )
        return channel

    def write(self, topic: str, message: Message, log_time_s: float) -> None:
        data = json.dumps(message.model_dump()).encode()
        self.write_json(topic, type(message), data, log_time_s)
        if self._scene is not None:
            with self._lock:
                self._observe(topic, message, log_time_s)

    def write_values(
        self,
        topic: str,
        model: type[Message],
        values: Sequence[float],
        data: bytes,
        log_time_s: float,
    ) -> None:
        """A pose or reference (a FAST_FIELDS model) given its values and their JSON `data`: written as
        `write` writes its message, and the scene takes the newest of each key when it is next drawn."""
        self.write_json(topic, model, data, log_time_s)
        if self._scene is not None:
            with self._lock:
                if self._closed:
                    return
                if self._scene_due(log_time_s):
                    self._write_pending_scene()
                self._pend(model, [topic], np.array([values], np.float64))
                self._seen(log_time_s)

    def write_rows(
        self, model: type[Message], topics: Sequence[str], values: Array, data: Sequence[bytes], log_time_s: float
    ) -> None:
        """`write_values` of many poses or references that arrived together (a process's batch): per topic its
        row of `values` and its JSON in `data`, under one lock."""
        if not topics:
            return
        log_ns = int(log_time_s * 1e9)
        with self._lock:
            if self._closed:
                return
            loggers = self._loggers
            for topic, payload in zip(topics, data, strict=True):
                log = loggers.get(topic)
                if log is None:
                    log = self._logger(topic, model)
                log(payload, log_ns)
            self.written.update(topics)
            self.messages += len(topics)
            if self._scene is not None:
                if self._scene_due(log_time_s):
                    self._write_pending_scene()
                self._pend(model, topics, values)
                self._seen(log_time_s)
            self._flush_if_due()

    def _pend(self, model: type[Message], topics: Sequence[str], values: Array) -> None:
        """Under the lock: rows written by value, kept for the next scene."""
        self._pending_seq += 1
        self._pending[model, topics[0]] = (self._pending_seq, topics, values)

    def _write_pending_scene(self) -> None:
        """The scene as it stood at the last message: what `write_values` kept fed in, then drawn."""
        assert self._scene is not None
        for (model, _), (_, topics, values) in sorted(self._pending.items(), key=lambda item: item[1][0]):
            self._scene.observe_rows(model, topics, values)  # type: ignore[arg-type]  # in the order written: the newest wins
        self._pending.clear()
        if self._scene.poses and self._last_log_s is not None:
            started = time.thread_time()  # the CPU it took: a recorder below the robots waits for them meanwhile
            self._write_scene(self._last_log_s)
            if self.scene_share is not None:  # the next one no sooner than its cost allows
                cost_s = time.thread_time() - started
                self._next_scene_s = max(self._next_scene_s, self._last_log_s + cost_s / self.scene_share)

    def _scene_due(self, log_time_s: float) -> bool:
        """Whether `log_time_s` passes the next scene instant (and if so, the one after is set)."""
        if log_time_s >= self._next_scene_s and self._last_log_s is not None and log_time_s > self._last_log_s:
            self._next_scene_s = log_time_s + self.scene_period_s
            return True
        return False

    def _seen(self, log_time_s: float) -> None:
        self._last_log_s = log_time_s if self._last_log_s is None else max(self._last_log_s, log_time_s)

    def _observe(self, topic: str, message: Message, log_time_s: float) -> None:
        """Feed the scene; when the log time passes the next scene instant, write the scene as it
        stood at the previous message (so every robot of one sim step is in it)."""
        assert self._scene is not None
        if self._closed:
            return
        if self._scene_due(log_time_s):
            self._write_pending_scene()
        self._scene.observe(topic, message)
        self._seen(log_time_s)

    def _write_scene(self, t_s: float) -> None:
        assert self._scene is not None
        scene = self._scene.snapshot(t_s)
        log_ns = int(t_s * 1e9)
        update, transforms = scene_update(scene), frame_transforms(scene)
        error = formation_error(scene, self._scene.levels)
        for topic, kind, data in (
            (SCENE_TOPIC, type(update), update.encode()),
            (TF_TOPIC, type(transforms), transforms.encode()),
        ):
            self._foxglove_channel(topic, kind).log(data, log_time=log_ns)
        self._json_channel(ERROR_TOPIC, "FormationError", error_json_schema()).log(encode_error(error), log_time=log_ns)
        safety = safety_summary(scene)
        channel = self._json_channel(SAFETY_TOPIC, "SafetySummary", SafetySummary.model_json_schema())
        channel.log(safety.model_dump_json().encode(), log_time=log_ns)
        for topic in (SCENE_TOPIC, TF_TOPIC, ERROR_TOPIC, SAFETY_TOPIC):
            self.written[topic] += 1

    def flush(self) -> None:
        """Finish the chunk in progress and hand it to the OS: a SIGKILL loses nothing before this."""
        with self._lock:
            if not self._closed:
                self._writer.flush()
                self._last_flush = time.monotonic()

    def write_schemaless(self, topic: str, data: dict[str, Any], log_time_s: float) -> None:
        """A key with no model here (a newer sender's): its map as JSON on a channel whose schema is `{}`
        (any JSON)."""
        payload = json.dumps(data, default=repr).encode()
        with self._lock:
            if self._closed:
                return
            channel = self._channels.get(topic)
            if channel is None:  # the JSON schema that holds of any JSON (the writer gives every channel one)
                channel = self._new_channel(topic, "json", self._schema("Unknown", "jsonschema", lambda: b"{}"))
            self._add(topic, channel, payload, log_time_s)

    def write_json(self, topic: str, model: type[Message], data: bytes, log_time_s: float) -> None:
        with self._lock:
            if self._closed:
                return
            self._add(topic, self._channel(topic, model), data, log_time_s)

    def _add(self, topic: str, channel: foxglove.Channel, data: bytes, log_time_s: float) -> None:
        """Under the lock: one message (its publish time is its log time, as the writer has it), and a flush
        if one is due."""
        channel.log(data, log_time=int(log_time_s * 1e9))
        self.messages += 1
        self.written[topic] += 1
        self._flush_if_due()

    def _flush_if_due(self) -> None:
        """Under the lock: finish the chunk if the last was finished FLUSH_PERIOD_S ago."""
        if time.monotonic() - self._last_flush >= FLUSH_PERIOD_S:
            self._writer.flush()
            self._last_flush = time.monotonic()

    def close(self, metadata: Callable[[], dict[str, str]] | None = None) -> None:
        """Finish the file: the last scene, then `metadata()` (called once the last message is written,
        so counts it gives hold everything) as metadata `fleet-recording`, then the summary."""
        with self._lock:
            if self._closed:
                return
            if self._scene is not None and self._last_log_s is not None:
                self._write_pending_scene()
            if metadata is not None:
                self._writer.write_metadata(METADATA_NAME, metadata())
            self._closed = True
            self._writer.close()


def _ask_for_the_mission(
    session: zenoh.Session,
    keys: Keys,
    asked: Replies | None,
    heard: threading.Event,
    on_sample: Callable[[zenoh.Sample], None],
) -> Replies | None:
    """Until the fleet's start is in the recording, ask the fleet for it each flush: a recorder started
    after the leader set off, or one whose copy of the single put was dropped on the way, still gets
    it from the leader's answer. Returns the query under way (None once it is heard)."""
    if asked is not None:
        for reply in asked.take():
            if reply.ok is not None and not heard.is_set():
                on_sample(reply.ok)
    if heard.is_set():
        return None
    if asked is None or asked.complete:
        return get_all(session, keys.mission, FLUSH_PERIOD_S)
    return asked


def record_fleet(
    config: FleetConfig,
    path: str | Path,
    stop: threading.Event,
    config_text: str | None = None,
    options: RecordOptions | None = None,
) -> Ledger:
    """`fleet record`: the fleet's keys (all, or those `options` keep) into `path` until `stop`;
    returns what it received, wrote and knows it missed (also in the file's metadata).

    The same `Recording` as `fleet sim --record`, fed by an `Intake` from zenoh subscriptions on the
    fleet's keys and its liveliness tokens; drained every DRAIN_PERIOD_S and flushed every
    FLUSH_PERIOD_S even when the fleet is silent.
    """
    options = options or RecordOptions()
    scene_hz = options.rate_hz.get("scene")
    recording = Recording(
        path,
        config=config,
        config_text=config_text,
        scene_period_s=1.0 / scene_hz if scene_hz else SCENE_PERIOD_S,
        scene_share=None if scene_hz else SCENE_SHARE,  # a rate asked for is kept
    )
    scene = {"scene": json.dumps({"period_s": recording.scene_period_s, "share": recording.scene_share})}
    keys = Keys(config.fleet.name)
    groups = host_groups(config)
    intake = Intake(recording, keys, options, groups)
    started_s = time.time()

    finished = threading.Event()

    def finish() -> None:  # before the session closes: closing one can take seconds on a loaded machine
        if not finished.is_set():
            finished.set()
            intake.drain(within_s=FINAL_DRAIN_S)
            recording.close(
                metadata=lambda: {**intake.ledger.metadata(options.describe(), started_s, time.time()), **scene}
            )

    try:
        with open_session(config.zenoh) as session:
            for expression in options.key_expressions(keys, groups):
                session.declare_subscriber(expression, intake.arrived)
            LivelinessWatcher(session, keys, on_change=intake.alive)
            token = session.liveliness().declare_token(keys.recorder)
            log.info("recording %s to %s", keys.everything if options.whole else options.describe(), path)
            asked = _ask_for_the_mission(session, keys, None, intake.mission_heard, intake.arrived)
            next_flush = time.monotonic() + FLUSH_PERIOD_S
            while not stop.wait(DRAIN_PERIOD_S):
                intake.drain(stop=stop)
                if time.monotonic() >= next_flush:
                    asked = _ask_for_the_mission(session, keys, asked, intake.mission_heard, intake.arrived)
                    recording.flush()
                    next_flush = time.monotonic() + FLUSH_PERIOD_S
            finish()
            token.undeclare()
    finally:
        finish()  # if the session failed; after a normal stop it has been done
    log.info("wrote %s: %s", path, intake.ledger.summary())
    return intake.ledger
