"""The wire of fleet time: a query carrying the asker's send time, an answer carrying the server's two.

Queried on `fleet/<name>/time` (every time server answers there); msgpack maps like the rest of
the wire (`fleet.contract.wire`), decoded with its `decode`, so a bad payload is a `WireError`.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

from fleet.contract.wire import MAX_TIME_S, Message
from fleet.core.clock_sync import MAX_STRATUM

MonotonicTime = Annotated[float, Field(ge=-1.0e12, le=1.0e12, allow_inf_nan=False)]
"""A reading of the asker's monotonic clock: any origin, meaningful only to the asker."""
FleetTime = Annotated[float, Field(ge=0.0, le=MAX_TIME_S, allow_inf_nan=False)]


class TimeQuery(Message):
    """t1: when the asker sent the query, on its own monotonic clock (echoed back)."""

    t1: MonotonicTime
    asker: str = Field(default="", max_length=64)
    """The asking time server's id, so that a server does not answer itself ("" for a client)."""


class TimeReply(Message):
    """t2, t3: when the server received the query and sent this answer, in fleet time."""

    t1: MonotonicTime
    t2: FleetTime
    t3: FleetTime
    server: str = Field(min_length=1, max_length=64)
    root: str = Field(min_length=1, max_length=64)
    """The id of the server at the origin of this server's fleet time (itself when it is the root)."""
    stratum: Annotated[int, Field(ge=0, le=MAX_STRATUM)]
    lineage_s: Annotated[float, Field(ge=0.0, le=1.0e10, allow_inf_nan=False)]
    """How long this lineage of fleet time has run (see `fleet.core.clock_sync.ServerInfo`)."""
    uncertainty_s: Annotated[float, Field(ge=0.0, le=1.0e6, allow_inf_nan=False)]
    """Bound on how far the server's fleet time is from its root's."""
