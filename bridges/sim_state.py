"""Where a simulated vehicle was, kept on disk so that it outlives its agent as a real one would.

An in-process vehicle dies with its agent; a real vehicle stays where it stopped. So that an agent
`fleet launch` restarts finds its vehicle where the last one left it (and not back at the config's
start, metres behind its slot), the sim bridge keeps its pose (x, y, θ) a few times a second and a
restarted one starts from it.
"""

from __future__ import annotations

from pathlib import Path

from fleet.contract.kept import KEPT_DIR, Kept

SAVE_PERIOD_S = 0.1
"""How often the pose is written: a restarted vehicle starts at most this old a pose behind (speed × 0.1 s)."""


def state_path(fleet: str, robot_key: str) -> Path:
    """out/sim-state/<fleet>/<L-I-J>.json, beside the SITL rovers' out/sitl-state/."""
    return KEPT_DIR / "sim-state" / fleet / f"{robot_key.replace('/', '-')}.json"


class VehicleMemory(Kept):
    """One vehicle's pose on disk: `save(now, x, y, θ)`, `load` the last one."""

    def __init__(self, path: Path) -> None:
        super().__init__(path, 3, SAVE_PERIOD_S)
