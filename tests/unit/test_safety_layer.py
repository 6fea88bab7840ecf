"""The safety layer of one robot: its `[safety]` config, neighbours and obstacles from the wire."""

from __future__ import annotations

from pathlib import Path

import pytest

from fleet.config import ConfigError, parse_config

REPO = Path(__file__).resolve().parents[2]
EXAMPLE1 = (REPO / "configs" / "example1.toml").read_text()


def with_separation(separation_m: float) -> str:
    return EXAMPLE1.replace("max_omega_radps = 2.0", f"max_omega_radps = 2.0\nmin_separation_m = {separation_m}")


def test_safety_is_on_by_default_when_the_config_names_a_separation() -> None:
    unnamed = parse_config(EXAMPLE1)  # the 0.5 m default is preflight's threshold only
    assert not unnamed.safety.on(unnamed.robot)
    config = parse_config(with_separation(0.5))
    assert config.safety.on(config.robot)
    limits = config.safety.limits(config.robot)
    assert limits.min_separation_m == 0.5 and limits.max_speed_mps == 2.0 and limits.gain_per_s == 4.0
    none = parse_config(with_separation(0.0))
    assert not none.safety.on(none.robot)
    off = parse_config(with_separation(0.5) + "\n[safety]\nenabled = false\n")
    assert not off.safety.on(off.robot)
    on = parse_config(EXAMPLE1 + "\n[safety]\nenabled = true\n")
    assert on.safety.on(on.robot)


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
        parse_config(with_separation(0.5) + f"\n[safety]\n{table}\n", "x.toml")
    assert field in str(caught.value)
