"""Where the MAVLink 2 signing key comes from: `[bridge] signing_key`, else the environment."""

from __future__ import annotations

import os
import re
from collections.abc import Mapping

from fleet.config import SIGNING_KEY_ENV

_HEX64 = re.compile(r"^[0-9a-fA-F]{64}$")


class SigningKeyError(ValueError):
    """A signing key that is not 64 hex digits (32 bytes)."""


def parse_key(text: str, source: str) -> bytes:
    """32 key bytes from 64 hex digits; the error names where the text came from."""
    text = text.strip()
    if not _HEX64.match(text):
        raise SigningKeyError(f"{source}: a MAVLink signing key is 64 hex digits (got {len(text)} characters)")
    return bytes.fromhex(text)


def resolve_key(configured: str | None, environ: Mapping[str, str] = os.environ) -> bytes | None:
    """The key the bridge signs with, or None for an unsigned link. The config wins over
    $FLEET_MAVLINK_SIGNING_KEY; an empty variable counts as unset."""
    if configured:
        return parse_key(configured, "[bridge] signing_key")
    from_env = environ.get(SIGNING_KEY_ENV, "").strip()
    if from_env:
        return parse_key(from_env, f"${SIGNING_KEY_ENV}")
    return None
