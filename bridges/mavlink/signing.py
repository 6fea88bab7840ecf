"""Where the MAVLink 2 signing key comes from, for the bridge and the SITL rover alike:
`[bridge] signing_key`, else $FLEET_MAVLINK_SIGNING_KEY, else the `mavlink.key` that
`fleet keys` wrote into `[security] dir` (`FleetConfig.mavlink_signing_key` reads the config)."""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from pathlib import Path

from bridges.schema import SIGNING_KEY_ENV

KEY_FILE = "mavlink.key"

_HEX64 = re.compile(r"^[0-9a-fA-F]{64}$")


class SigningKeyError(ValueError):
    """A signing key that is not 64 hex digits (32 bytes)."""


def parse_key(text: str, source: str) -> bytes:
    """32 key bytes from 64 hex digits; the error names where the text came from."""
    text = text.strip()
    if not _HEX64.match(text):
        raise SigningKeyError(f"{source}: a MAVLink signing key is 64 hex digits (got {len(text)} characters)")
    return bytes.fromhex(text)


def resolve_key(
    configured: str | None, environ: Mapping[str, str] = os.environ, key_file: Path | None = None
) -> bytes | None:
    """The key the link signs with, or None for an unsigned link. The config wins over
    $FLEET_MAVLINK_SIGNING_KEY (an empty variable counts as unset), which wins over `key_file`."""
    if configured:
        return parse_key(configured, "[bridge] signing_key")
    from_env = environ.get(SIGNING_KEY_ENV, "").strip()
    if from_env:
        return parse_key(from_env, f"${SIGNING_KEY_ENV}")
    if key_file is not None and key_file.is_file():
        try:
            return parse_key(key_file.read_text(), str(key_file))
        except OSError as error:
            raise SigningKeyError(f"{key_file}: cannot read the signing key: {error.strerror}") from None
    return None
