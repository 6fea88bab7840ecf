"""The small fleet the safety-layer tests share: a leader on a line at 1 m/s and two robots 2 m to
either side of it, simulated vehicles, separation 0.5 m (safety on) unless told otherwise."""

from __future__ import annotations


def small_fleet_toml(rate_hz: float = 10.0, min_separation_m: float | None = 0.5, bridge: bool = True) -> str:
    """The fleet as TOML text; further tables may be appended. `min_separation_m` None leaves it unwritten
    (safety off by default); `bridge` False leaves `[bridge]` out so that `[robot]` is the last table."""
    text = f"""
[fleet]
name = "mem"
rate_hz = {rate_hz}
[leader]
path = "line"
speed_mps = 1.0
[[levels]]
children = 2
offsets = [[0.0, 2.0], [0.0, -2.0]]
[robot]
max_speed_mps = 2.0
max_omega_radps = 2.0
"""
    if min_separation_m is not None:
        text += f"min_separation_m = {min_separation_m}\n"
    if bridge:
        text += '[bridge]\nkind = "sim"\n'
    return text
