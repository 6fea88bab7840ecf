"""The few parameters a SITL rover shows a ground station: Rover 4.7 names, fleet values.

Enough for MAVProxy, QGroundControl and MAVSDK to finish their parameter download, named as the
4.7 the rover reports in AUTOPILOT_VERSION (4.7 renamed SYSID_THISMAV to MAV_SYSID and SYSID_MYGCS
to MAV_GCS_SYSID). WP_SPEED, ATC_STR_RAT_MAX and WP_RADIUS are live: the dispatch hands changes
to the autopilot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

# MAV_PARAM_TYPE
INT8 = 2
INT16 = 4
INT32 = 6
REAL32 = 9
_INTEGER_TYPES = {INT8, INT16, INT32}


@dataclass(frozen=True)
class Param:
    name: str
    value: float
    type: int


class ParamTable:
    """An ordered table: PARAM_VALUE carries each parameter's index and the table's length."""

    def __init__(self, params: list[Param]) -> None:
        for param in params:
            if not 0 < len(param.name) <= 16:
                raise ValueError(f"parameter name {param.name!r} must be 1 to 16 characters")
        self._params = list(params)
        self._index = {param.name: i for i, param in enumerate(self._params)}

    def __len__(self) -> int:
        return len(self._params)

    def at(self, index: int) -> Param | None:
        return self._params[index] if 0 <= index < len(self._params) else None

    def find(self, name: str) -> tuple[int, Param] | None:
        index = self._index.get(name)
        return None if index is None else (index, self._params[index])

    def set(self, name: str, value: float) -> tuple[int, Param] | None:
        """Store a new value (rounded for integer types); None for an unknown name or a
        non-finite value, which Rover ignores."""
        found = self.find(name)
        if found is None or not math.isfinite(value):
            return None
        index, param = found
        stored = Param(name, float(round(value)) if param.type in _INTEGER_TYPES else float(value), param.type)
        self._params[index] = stored
        return index, stored


def rover_params(
    system_id: int, max_speed_mps: float, max_omega_radps: float, max_accel_mps2: float, wp_radius_m: float = 2.0
) -> ParamTable:
    return ParamTable(
        [
            Param("FORMAT_VERSION", 16, INT16),
            Param("MAV_SYSID", system_id, INT16),
            Param("MAV_GCS_SYSID", 255, INT16),
            Param("FRAME_CLASS", 1, INT8),
            Param("FRAME_TYPE", 0, INT8),
            Param("INITIAL_MODE", 0, INT8),
            Param("MODE_CH", 8, INT8),
            Param("MODE1", 0, INT8),
            Param("MODE2", 0, INT8),
            Param("MODE3", 0, INT8),
            Param("MODE4", 4, INT8),
            Param("MODE5", 15, INT8),
            Param("MODE6", 0, INT8),
            Param("ARMING_CHECK", 1, INT32),
            Param("ARMING_REQUIRE", 1, INT8),
            Param("CRUISE_SPEED", min(2.0, max_speed_mps), REAL32),
            Param("CRUISE_THROTTLE", 50, INT8),
            Param("WP_SPEED", max_speed_mps, REAL32),
            Param("WP_RADIUS", wp_radius_m, REAL32),
            Param("WP_PIVOT_ANGLE", 60, INT16),
            Param("ATC_STR_RAT_MAX", math.degrees(max_omega_radps), REAL32),
            Param("ATC_ACCEL_MAX", max_accel_mps2, REAL32),
            Param("ATC_DECEL_MAX", max_accel_mps2, REAL32),
            Param("FS_ACTION", 2, INT8),
            Param("FS_TIMEOUT", 1.5, REAL32),
            Param("FS_GCS_ENABLE", 0, INT8),
            Param("FENCE_ENABLE", 0, INT8),
            Param("GPS_TYPE", 1, INT8),
            Param("BATT_MONITOR", 4, INT8),
            Param("SERIAL0_PROTOCOL", 2, INT8),
            Param("SERIAL0_BAUD", 115, INT32),
        ]
    )
