"""Flat-earth conversion between metres north/east of a datum and latitude/longitude.

The same approximation ArduPilot's Location class makes over short distances: a degree of
latitude is a fixed length, a degree of longitude that length times cos(latitude of the datum).
"""

from __future__ import annotations

import math

METRES_PER_DEGREE = 0.011131884502145034 * 1e7
"""ArduPilot's LOCATION_SCALING_FACTOR (metres per 1e-7 degree) per degree of latitude."""


def _lon_scale(lat_deg: float) -> float:
    return max(math.cos(math.radians(lat_deg)), 0.01)


def offset_to_latlon(datum_deg: tuple[float, float], north_m: float, east_m: float) -> tuple[float, float]:
    """(lat_deg, lon_deg) of a point `north_m`, `east_m` from the datum (lat_deg, lon_deg)."""
    lat0_deg, lon0_deg = datum_deg
    lat_deg = lat0_deg + north_m / METRES_PER_DEGREE
    lon_deg = lon0_deg + east_m / (METRES_PER_DEGREE * _lon_scale(lat0_deg))
    return lat_deg, lon_deg


def latlon_to_offset(datum_deg: tuple[float, float], lat_deg: float, lon_deg: float) -> tuple[float, float]:
    """(north_m, east_m) of a point from the datum; the inverse of `offset_to_latlon`."""
    lat0_deg, lon0_deg = datum_deg
    north_m = (lat_deg - lat0_deg) * METRES_PER_DEGREE
    east_m = (lon_deg - lon0_deg) * METRES_PER_DEGREE * _lon_scale(lat0_deg)
    return north_m, east_m
