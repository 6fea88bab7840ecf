from pathlib import Path

import pytest

from bridges.mavlink.signing import SigningKeyError, fleet_key
from fleet.config import parse_config

BASE = """
[fleet]
name = "s"
[[levels]]
children = 1
offsets = [[-1.0, 0.0]]
"""


def test_the_key_that_fleet_keys_wrote_is_used_when_nothing_else_says(tmp_path: Path) -> None:
    (tmp_path / "mavlink.key").write_text("ab" * 32 + "\n")
    config = parse_config(BASE + f'[security]\ndir = "{tmp_path}"\n')
    assert fleet_key(config, {}) == bytes.fromhex("ab" * 32)
    assert fleet_key(config, {"FLEET_MAVLINK_SIGNING_KEY": "cd" * 32}) == bytes.fromhex("cd" * 32)
    assert fleet_key(parse_config(BASE), {}) is None


def test_a_damaged_key_file_is_named(tmp_path: Path) -> None:
    (tmp_path / "mavlink.key").write_text("not a key")
    config = parse_config(BASE + f'[security]\ndir = "{tmp_path}"\n')
    with pytest.raises(SigningKeyError, match="mavlink.key"):
        fleet_key(config, {})
