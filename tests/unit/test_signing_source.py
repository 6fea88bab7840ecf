from pathlib import Path

import pytest

from bridges.mavlink.signing import SigningKeyError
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
    assert config.mavlink_signing_key({}) == bytes.fromhex("ab" * 32)
    assert config.mavlink_signing_key({"FLEET_MAVLINK_SIGNING_KEY": "cd" * 32}) == bytes.fromhex("cd" * 32)
    assert parse_config(BASE).mavlink_signing_key({}) is None


def test_a_damaged_key_file_is_named(tmp_path: Path) -> None:
    (tmp_path / "mavlink.key").write_text("not a key")
    config = parse_config(BASE + f'[security]\ndir = "{tmp_path}"\n')
    with pytest.raises(SigningKeyError, match=r"mavlink\.key"):
        config.mavlink_signing_key({})
