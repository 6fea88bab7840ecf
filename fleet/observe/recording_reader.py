"""Reading a recording back, finished or not.

A recorder killed mid-run leaves an MCAP with no summary or footer and perhaps half a chunk at
the end. Reading it front to back with mcap's `StreamReader` yields every record up to the
last finished chunk and then `EndOfFile`; a finished file reads the same way. So one sequential
pass serves both, and says whether the file was finished.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader


@dataclass(frozen=True)
class RecordedMessage:
    topic: str
    schema_name: str
    message_encoding: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes


@dataclass
class RecordingContents:
    """Messages in log-time order, metadata records by name, and whether the file was finished."""

    messages: list[RecordedMessage] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    finished: bool = False

    def topics(self) -> set[str]:
        return {m.topic for m in self.messages}


def read_recording(path: str | Path) -> RecordingContents:
    """Everything readable in `path`, in log-time order (a killed recorder's file up to its last flush)."""
    contents = RecordingContents()
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    with open(path, "rb") as stream:
        try:
            for record in StreamReader(stream, skip_magic=False).records:
                if isinstance(record, Message):
                    channel = channels.get(record.channel_id)
                    if channel is None:
                        continue
                    schema = schemas.get(channel.schema_id)
                    contents.messages.append(
                        RecordedMessage(
                            channel.topic,
                            schema.name if schema is not None else "",
                            channel.message_encoding,
                            record.log_time,
                            record.publish_time,
                            record.data,
                        )
                    )
                elif isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Metadata):
                    contents.metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Footer):
                    contents.finished = True
        except (McapError, EOFError):
            pass  # a truncated tail: keep what came before it
    contents.messages.sort(key=lambda m: m.log_time_ns)
    return contents
