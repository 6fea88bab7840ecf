"""The safety layer of one robot: its `[safety]` config, neighbours and obstacles from the wire."""

from __future__ import annotations

from pathlib import Path

import pytest

from fleet.config import ConfigError, parse_config

REPO = Path(__file__).resolve().parents[2]
EXAMPLE1 = (REPO / "configs" / "example1.toml").read_text()


def test_safety_is_on_by_default_whenever_a_separation_is_set() -> None:
    config = parse_config(EXAMPLE1)
    assert config.safety.on(config.robot)
    limits = config.safety.limits(config.robot)
    assert limits.min_separation_m == 0.5 and limits.max_speed_mps == 2.0 and limits.gain_per_s == 4.0
    none = parse_config(EXAMPLE1.replace("max_omega_radps = 2.0", "max_omega_radps = 2.0\nmin_separation_m = 0.0"))
    assert not none.safety.on(none.robot)
    off = parse_config(EXAMPLE1 + "\n[safety]\nenabled = false\n")
    assert not off.safety.on(off.robot)


@pytest.mark.parametrize(
    "table, field",
    [
        ("sensing_radius_m = 0.5", "safety.sensing_radius_m"),
        ("gain_per_s = 0.0", "safety.gain_per_s"),
        ("margin_m = -1.0", "safety.margin_m"),
        ("radius = 2.0", "safety.radius"),
    ],
)
def test_bad_safety_fields_are_named(table: str, field: str) -> None:
    with pytest.raises(ConfigError) as caught:
        parse_config(EXAMPLE1 + f"\n[safety]\n{table}\n", "x.toml")
    assert field in str(caught.value)
